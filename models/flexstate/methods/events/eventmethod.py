"""The fold-event method (``method: "events"`` in a model file): what ``flexstate train
--preset static`` serves where the course of the folds tells the actions apart out of fold
(``flexstate.methods.events.events``). It reads every frame (stride 1), keeps the episode's frames at 64 x 64
(4 KiB a frame, at most MAX_EVENT_FRAMES), and answers at the episode's end: the event
numbers need the whole course. Until then its belief is 1/A and it makes no early decision;
an episode unlike every training episode ends ``unknown`` (reason ``novel``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from flexstate.config import FlexConfig
from flexstate.learning import EpisodeData, TrainingSet, refit_actions, with_lineage
from flexstate.methods.events.events import (
    N_FEATURES,
    SIDE,
    EventReadout,
    event_features,
    small_frames,
)
from flexstate.methods.events.foldshape import (
    N_ALL,
    N_SHAPE,
    STAGE_TARGET,
    FoldWatch,
    ShapeReadout,
    shape_features,
)
from flexstate.methods.method import (
    UNKNOWN,
    ClassifyResult,
    Decision,
    EpisodeEnd,
    MethodBase,
    OnlineStep,
    check_frames,
    run_episode,
)

__all__ = ["EventMethodModel", "EventEpisode", "MAX_EVENT_FRAMES", "READERS", "best_reader",
           "still_features_of_videos"]

MAX_EVENT_FRAMES = 36_000     # 20 min at 30 frames/s (144 MiB); later frames are not kept

# The still-scene readers, by name: (read-out class, numbers of an episode's 64 x 64 frames,
# how many). "events": the course of folds seen through the arms at the border
# (flexstate.methods.events.events); "shape": the folded result against the flat object (flexstate.methods.events.foldshape).
READERS: dict[str, tuple[Any, Any, int]] = {
    "events": (EventReadout, event_features, N_FEATURES),
    "shape": (ShapeReadout, shape_features, N_ALL),
}


def best_reader(numbers: dict[str, np.ndarray], y: np.ndarray, n_actions: int,
                target: float | None = None) -> tuple[str, Any, dict[str, float]]:
    """The reader with the highest leave-one-out balanced accuracy on the training episodes
    (the first named on a tie: the fold events), its fitted read-out, and every candidate's
    estimate. What ``train --preset static`` serves and ``evaluate`` reads a split with.
    ``target``: the early decisions' precision (None: the reader's own default)."""
    fitted = {kind: READERS[kind][0]().fit(X, y, n_actions, target) for kind, X in numbers.items()}
    loo = {kind: float(r.loo_balanced_accuracy_) for kind, r in fitted.items()}
    kind = max(loo, key=lambda k: (loo[k], -list(loo).index(k)))
    return kind, fitted[kind], loo


def still_features_of_videos(paths: Sequence[Any], progress: Any = None, kinds: Sequence[str] = tuple(READERS)
                             ) -> tuple[dict[str, np.ndarray], list[int]]:
    """Every reader's numbers of video files read at every frame, one video in memory at a
    time (at 64 x 64): ({kind: (N, n)}, frames per video)."""
    from flexstate.errors import DatasetError
    from flexstate.io.data import iter_frames
    from flexstate.methods.flex.silhouette import reduce_frame

    out: dict[str, list[np.ndarray]] = {k: [] for k in kinds}
    lengths = []
    for p in paths:
        small, shape = [], None
        for img in iter_frames(p, 1):
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                raise DatasetError(f"{p}: frame {len(small)} has shape {img.shape}, earlier frames {shape}")
            small.append(reduce_frame(img))
        s = np.stack(small) if small else np.zeros((0, SIDE, SIDE), np.uint8)
        for k in kinds:
            out[k].append(READERS[k][1](s))
        lengths.append(len(small))
        if progress:
            progress(1)
    return {k: np.array(v).reshape(len(paths), READERS[k][2]) for k, v in out.items()}, lengths


class EventEpisode:
    """One episode: its frames at 64 x 64 until the end, then the reader's answer. The folded
    shape reads its folds as they happen (``FoldWatch``, no frames kept) and may decide early,
    at a stage its training record vouches for (``StageRule``); the fold events never do."""

    def __init__(self, model: EventMethodModel, record: bool = False) -> None:
        self.model = model
        self._record = record
        self._frames: list[np.ndarray] = []
        self._watch = FoldWatch() if model.reader == "shape" else None
        # The folded shape's early decisions at a stage of the folds (None: final only).
        self._stages = model.readout.stages_ if isinstance(model.readout, ShapeReadout) else None
        self._seen = 0
        self.dropped = 0           # frames past MAX_EVENT_FRAMES
        self.decision: Decision | None = None
        A = len(model.actions)
        self._step = OnlineStep(np.zeros(A), np.full(A, 1.0 / A), np.full(A, 1.0 / A), 0)
        self._features: np.ndarray | None = None
        self.unknown_reason: str | None = None      # never early: "novel" is said at the end

    def evidence(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return small_frames(frames), np.zeros(len(frames), dtype=bool)

    def step(self, evidence: np.ndarray | None, frame: int) -> OnlineStep:
        if evidence is None:
            return self._step
        if self._seen >= MAX_EVENT_FRAMES:
            self.dropped += 1
            return self._step
        self._seen += 1
        self._features = None
        if self._watch is None:
            self._frames.append(np.asarray(evidence, dtype=np.uint8))
            return self._step
        stage = self._watch.add(evidence)
        if stage is None or self._stages is None or self.decision is not None:
            return self._step
        said = self._stages.decide(stage, self._watch.stages[stage - 1, 1:])
        if said is None:
            return self._step
        c, probability = said
        A = len(self.model.actions)
        p = np.full(A, (1.0 - probability) / max(A - 1, 1))
        p[c] = probability
        self.decision = Decision(c, self.model.actions[c], probability, int(frame), "early")
        self._step = OnlineStep(np.log(p), p, p, c)     # the belief the decision states, from now on
        return OnlineStep(np.log(p), p, p, c, fired=self.decision)

    def features(self) -> np.ndarray:
        if self._features is None:
            if self._watch is not None:
                f = np.r_[self._watch.numbers(), self._watch.stages.ravel()]
            else:
                f = READERS[self.model.reader][1](np.stack(self._frames) if self._frames
                                                  else np.zeros((0, SIDE, SIDE), np.uint8))
            self._features = f[:self.model.n_numbers]
        return self._features

    def learning_data(self) -> dict[str, np.ndarray] | None:
        """``{reader: (1, n)}``: this episode's numbers (``{"events": (1, 4)}`` for the fold
        events); None when not recording or empty."""
        if not self._record or not self._seen:
            return None
        return {self.model.reader: self.features()[None, :]}

    def final(self, frame: int | None) -> EpisodeEnd | None:
        if not self._seen:
            return None
        m = self.model
        f = self.features()
        p = m.readout.predict_proba(f)
        a = int(np.argmax(p))
        novel = m.readout.is_novel(f)
        belief = OnlineStep(np.log(np.clip(p, 1e-12, 1)), p, p, a, novel=novel)   # its only one
        if novel:      # unlike every training episode: "I don't know"
            return EpisodeEnd(Decision(-1, UNKNOWN, float(p[a]), int(frame or 0), "novel"), belief)
        return EpisodeEnd(Decision(a, m.actions[a], float(m.readout.precision_[a]), int(frame or 0), "final"),
                          belief)


class EventMethodModel(MethodBase):
    """The fitted fold-event method.

    >>> X = np.array([[5, 1, 0, .05], [5, 1, 0, .08], [5, .9, 0, .06], [5, 1, 0, .07],
    ...               [4, 0, 0, .6], [5, .5, 1, .1], [5, .5, 0, .5], [4, .3, 0, .4]])
    >>> m = EventMethodModel.fit_from_features(X, np.array([0, 0, 0, 0, 1, 1, 1, 1]), actions=("good", "bad"))
    >>> m.method, m.stride, m.meta["estimates"]["loo_balanced_accuracy"]
    ('events', 1, 0.75)
    """

    method = "events"
    MIN_EPISODES = 2

    def __init__(self, *, config: FlexConfig, actions: Sequence[str], readout: EventReadout | ShapeReadout,
                 meta: dict[str, Any] | None = None, training: TrainingSet | None = None,
                 reader: str = "events") -> None:
        if reader not in READERS:
            raise ValueError(f"reader {reader!r} is not one of {sorted(READERS)}")
        self.config = config
        self.actions = tuple(actions)
        self.readout = readout
        self.meta = dict(meta or {})
        self.training = training
        self.reader = reader        # which still-scene reader (READERS)

    @property
    def stage_target(self) -> float | None:
        """The precision the folded shape's stages were chosen at (kept through refits)."""
        return (self.meta.get("estimates") or {}).get("target_precision")

    @property
    def n_numbers(self) -> int:
        """An episode's numbers: the reader's, but only the final N_SHAPE for a folded-shape
        model written before the stages (its kept episodes have no more)."""
        if isinstance(self.readout, ShapeReadout) and self.readout.stages_ is None:
            return N_SHAPE
        return READERS[self.reader][2]

    @property
    def model_id(self) -> str:
        h = hashlib.sha256()
        h.update(b"events\0")
        if self.reader != "events":     # the fold events' ids stay what they were
            h.update(self.reader.encode() + b"\0")
        h.update("\0".join(self.actions).encode())
        for a in self.readout.to_arrays().values():
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:12]

    def new_episode(self, seed: int | None = None, record: bool = False) -> EventEpisode:
        return EventEpisode(self, record)

    def classify_frames(self, frames: np.ndarray, frame_numbers: np.ndarray | None = None,
                        rng: Any = None) -> ClassifyResult:
        frames = check_frames(frames, self.frame_shape)
        if frame_numbers is None:
            frame_numbers = np.arange(len(frames))
        return run_episode(self.new_episode(), frames, np.asarray(frame_numbers), self.actions)

    # -- fitting -------------------------------------------------------------------------
    @classmethod
    def fit_from_features(cls, X: np.ndarray, y: np.ndarray, *, actions: Sequence[str],
                          meta: dict[str, Any] | None = None, online: Sequence[bool] | None = None,
                          config: FlexConfig | None = None, reader: str = "events",
                          readout: EventReadout | ShapeReadout | None = None,
                          target: float | None = None) -> EventMethodModel:
        """Fit ``reader``'s read-out on its numbers ``X`` (N, n) (or take one already fitted on
        them, ``readout``: ``best_reader``'s)."""
        if reader not in READERS:
            raise ValueError(f"reader {reader!r} is not one of {sorted(READERS)}")
        X = np.asarray(X, dtype=np.float64).reshape(len(y), -1)
        widths = {READERS[reader][2], N_SHAPE} if reader == "shape" else {READERS[reader][2]}
        if X.shape[1] not in widths:       # the folded shape's numbers without stages: an older file's
            raise ValueError(f"{reader} numbers are {X.shape[1]} wide, expected {sorted(widths)}")
        readout = readout if readout is not None else READERS[reader][0]().fit(X, y, len(actions), target)
        meta = dict(meta or {})
        meta["estimates"] = {"reader": reader, "loo_balanced_accuracy": readout.loo_balanced_accuracy_,
                             "precision_per_action": dict(zip(actions, readout.precision_.round(4).tolist(),
                                                               strict=True)),
                             "feature_means": {a: X[np.asarray(y) == c].mean(0).round(3).tolist()
                                               for c, a in enumerate(actions) if np.any(np.asarray(y) == c)},
                             "target_precision": None, "threshold": None}
        stages = getattr(readout, "stages_", None)
        if stages is not None:     # the folded shape's early decisions, stage by stage
            meta["estimates"]["early_by_stage"] = stages.summary(tuple(actions))
            meta["estimates"]["target_precision"] = STAGE_TARGET if target is None else target
        meta["fitted_episodes"] = len(y)
        flags = list(online) if online is not None else [False] * len(y)
        training = TrainingSet([EpisodeData(actions[int(c)], {reader: X[i:i + 1]}, bool(o))
                                for i, (c, o) in enumerate(zip(y, flags, strict=True))])
        cfg = (config or FlexConfig()).replace(stride=1)
        return cls(config=cfg, actions=actions, readout=readout, meta=meta, training=training, reader=reader)

    @classmethod
    def fit(cls, sequences: Sequence[np.ndarray], labels: Sequence[str], *,
            actions: Sequence[str] | None = None, meta: dict[str, Any] | None = None,
            config: FlexConfig | None = None, progress: Any = None,
            reader: str | None = "events") -> EventMethodModel:
        """Fit on full-rate frame sequences (T_i, H, W) uint8, one label each, with ``reader``
        (None: the one that wins out of fold, ``best_reader``)."""
        actions = tuple(actions) if actions is not None else tuple(sorted(set(labels)))
        kinds = tuple(READERS) if reader is None else (reader,)
        numbers: dict[str, list[np.ndarray]] = {k: [] for k in kinds}
        for s in sequences:
            small = small_frames(check_frames(s, None, "training sequence"))
            for k in kinds:
                numbers[k].append(READERS[k][1](small))
            if progress:
                progress(1)
        y = np.array([actions.index(lab) for lab in labels])
        meta = dict(meta or {})
        if len(sequences):
            meta.setdefault("frame_shape", [int(s) for s in np.shape(sequences[0])[1:3]])
        X = {k: np.array(v) for k, v in numbers.items()}
        if reader is None:
            return cls.fit_best(X, y, actions=actions, meta=meta, config=config)
        return cls.fit_from_features(X[reader], y, actions=actions, meta=meta, config=config, reader=reader)

    @classmethod
    def fit_best(cls, numbers: dict[str, np.ndarray], y: np.ndarray, *, actions: Sequence[str],
                 meta: dict[str, Any] | None = None, config: FlexConfig | None = None,
                 target: float | None = None) -> EventMethodModel:
        """The model of the reader that wins out of fold (``best_reader``) on every reader's
        numbers; its estimates name each candidate's leave-one-out balanced accuracy."""
        y = np.asarray(y)
        kind, readout, loo = best_reader(numbers, y, len(actions), target)
        model = cls.fit_from_features(numbers[kind], y, actions=actions, meta=meta, config=config,
                                      reader=kind, readout=readout, target=target)
        model.meta["estimates"]["candidates"] = loo
        return model

    # -- on-line learning ------------------------------------------------------------------
    def training_shapes(self) -> dict[str, tuple[int, ...]]:
        return {self.reader: (self.n_numbers,)}

    def learn(self, data: dict[str, np.ndarray], label: str, suspect: bool = False) -> EventMethodModel:
        x = np.asarray(data[self.reader], dtype=np.float64).reshape(1, self.n_numbers)
        ep = EpisodeData(label, {self.reader: x}, online=True, suspect=suspect, fitted=False)
        return EventMethodModel(config=self.config, actions=self.actions, readout=self.readout, meta=self.meta,
                                training=(self.training or TrainingSet()).added(ep), reader=self.reader)

    def refit_actions(self) -> tuple[str, ...]:
        return refit_actions(self.actions, self.training, self.MIN_EPISODES)

    def refit(self) -> EventMethodModel | None:
        actions = self.refit_actions()
        if len(actions) < 2:
            return None
        assert self.training is not None
        eps = [e for e in self.training.episodes if e.label in actions]
        X = np.concatenate([e.arrays[self.reader] for e in eps])
        y = np.array([actions.index(e.label) for e in eps])
        model = EventMethodModel.fit_from_features(X, y, actions=actions, meta=self.meta,
                                                   online=[e.online for e in eps], config=self.config,
                                                   reader=self.reader, target=self.stage_target)
        model.training = self.training.with_fitted([e.label in actions for e in self.training.episodes])
        model.meta = with_lineage(model.meta, self.model_id)
        model.meta["refits"] = int(self.meta.get("refits", 0)) + 1
        return model

    def answer_recorded(self, data: dict[str, np.ndarray]) -> tuple[str | None, float]:
        """The final answer (None: novel) and its precision on an episode's event numbers."""
        f = np.asarray(data[self.reader], dtype=np.float64).reshape(self.n_numbers)
        p = self.readout.predict_proba(f)
        a = int(np.argmax(p))
        if self.readout.is_novel(f):
            return None, float(p[a])
        return self.actions[a], float(self.readout.precision_[a])

    def cv_fit(self, training: TrainingSet) -> EventMethodModel:
        """The nearest-neighbour read-out on ``training`` alone (the gate's cross-validation)."""
        actions = refit_actions(self.actions, training, self.MIN_EPISODES)
        if len(actions) < 2:
            raise ValueError(f"a fold keeps fewer than two actions with {self.MIN_EPISODES} episodes")
        eps = [e for e in training.episodes if e.label in actions]
        X = np.concatenate([e.arrays[self.reader] for e in eps])
        y = np.array([actions.index(e.label) for e in eps])
        return EventMethodModel.fit_from_features(X, y, actions=actions, config=self.config, reader=self.reader,
                                                  target=self.stage_target)

    # -- the model file ------------------------------------------------------------------
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        header: dict[str, Any] = {"config": self.config.to_dict()}
        if self.reader != "events":     # absent: the fold events (files written before the shape reader)
            header["reader"] = self.reader
        return header, self.readout.to_arrays()

    @classmethod
    def from_arrays(cls, header: dict[str, Any], arrays: dict[str, np.ndarray], actions: Sequence[str],
                    meta: dict[str, Any]) -> EventMethodModel:
        arrays = {k: v for k, v in arrays.items() if not k.startswith("train.")}
        config = FlexConfig.from_dict(header["config"])
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise ValueError(f"array {name!r} holds non-finite values")
        reader = header.get("reader", "events")
        if reader not in READERS:
            raise ValueError(f"still-scene reader {reader!r} is unknown (known: {sorted(READERS)})")
        readout = READERS[reader][0].from_arrays(arrays, len(actions))
        return cls(config=config, actions=actions, readout=readout, meta=meta, reader=reader)
