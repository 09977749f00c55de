"""The methods: the contract every model implements (``method``: ``Method``, ``EpisodeReader``,
``LearningMethod``, ``registry()``), the stopping rule they share (``stopping``) and the three methods beneath it: ``paper`` (Bergström et
al.), ``flex`` (flexstate's own, the default) and ``events`` (still scenes)."""
