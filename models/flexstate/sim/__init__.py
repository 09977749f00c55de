"""Cloth simulators that write datasets in the learning core's on-disk format.

Two scenarios, the paper's two experiments (docs/method.md, "Experiments and presets"):

- ``dynamic``: a high-speed robot swings a thin cloth up and tries to grasp its lower rim
  in the air (``flexstate.sim.dynamic``); 1000 frames/s, labels decided by the physics.
- ``static``: a person folds a T-shirt on a table, well or badly (``flexstate.sim.static``);
  30 frames/s.

``simulate_dataset`` writes ``DIR/<action>/<sequence>.avi`` (lossless FFV1) and
``DIR/manifest.json``; each scenario module has ``simulate_sequence(params, rng)`` for one
sequence in memory. See docs/simulators.md.
"""

from flexstate.sim.dataset import SCENARIOS, Scenario, parse_per_class, simulate_dataset

__all__ = ["SCENARIOS", "Scenario", "parse_per_class", "simulate_dataset"]
