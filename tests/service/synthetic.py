"""The daemon's tiny models, trained on the deforming ellipses of ``tests/synth.py``.

Two actions that a small model tells apart within a few frames: "widen" stretches a circle
into a wide ellipse, "heighten" into a tall one. Frames are small (64x64) and the model is
tiny (M=32, K=8, R=4, Q=3) so training takes about a second and the daemon runs at hundreds
of frames per second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flexstate.config import DecisionConfig, FeatureConfig, FlexConfig, ModelConfig
from flexstate.io.persist import save_model
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.paper.classify import PaperModel, fit_model
from synth import ELLIPSE_ACTIONS, ELLIPSE_SHAPE, ellipse_sequence

__all__ = ["ACTIONS", "SHAPE", "TINY_CONFIG", "TINY_FLEX", "train_tiny_model", "train_tiny_flex_model"]

ACTIONS = ELLIPSE_ACTIONS     # the tiny models' actions
SHAPE = ELLIPSE_SHAPE         # and their frame shape
TINY_CONFIG = ModelConfig(
    stride=2, n_shapemes=8, n_components=3, n_states=4, pseudo_count=0.5,
    kmeans_max_samples=20_000,
    features=FeatureConfig(n_keypoints=32, min_edge_points=16),
    decision=DecisionConfig(threshold=0.9, k=3, min_frames=4),
)


TINY_FLEX = FlexConfig(stride=2, n_folds=6, min_frames=4, evidence_penalty=1.0)


def train_sequences(n_per_action: int = 4, n_frames: int = 40, seed: int = 100
                    ) -> tuple[list[np.ndarray], list[str]]:
    seqs, labels = [], []
    for i in range(n_per_action):
        for action in ACTIONS:
            seqs.append(ellipse_sequence(action, n_frames, seed=seed + 2 * i + ACTIONS.index(action)))
            labels.append(action)
    return seqs, labels


def train_tiny_model(path: str | Path | None = None, config: ModelConfig = TINY_CONFIG) -> PaperModel:
    """Fit the tiny model on strided synthetic sequences; save it to ``path`` if given."""
    seqs, labels = train_sequences()
    strided = [s[:: config.stride] for s in seqs]
    model = fit_model(strided, labels, config)
    if path is not None:
        save_model(model, path)
    return model


def train_tiny_flex_model(path: str | Path | None = None, config: FlexConfig = TINY_FLEX) -> FlexMethodModel:
    """The same data, flexstate's own method; saved to ``path`` if given. Eight episodes an
    action: an early rule must fire on ``stopping.min_decisions(0.9)`` = 15 of them out of fold
    (with 6 an action no rule could be chosen, and the early path would go untested)."""
    seqs, labels = train_sequences(n_per_action=8)
    model = FlexMethodModel.fit([s[:: config.stride] for s in seqs], labels, config,
                                meta={"frame_shape": list(SHAPE)})
    if path is not None:
        save_model(model, path)
    return model


def recorded(model, frames: np.ndarray) -> dict[str, np.ndarray] | None:
    """What the daemon's episode reader records of one episode (``learning_data``), frames
    taken at the model's stride as the pipeline decimates them."""
    reader = model.new_episode(None, record=True)
    strided = frames[:: model.stride]
    ev, missing = reader.evidence(strided)
    for j in range(len(missing)):
        reader.step(None if missing[j] else ev[j], j * model.stride)
    return reader.learning_data()
