"""Synthetic test data for the daemon: deforming ellipses drawn with OpenCV, and a tiny model.

Two actions that a small model tells apart within a few frames: "widen" stretches a circle
into a wide ellipse, "heighten" into a tall one; both wobble a little so every frame differs.
Frames are small (64x64) and the model is tiny (M=32, K=8, R=4, Q=3) so training takes
about a second and the daemon runs at hundreds of frames per second.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flexstate.classify import FlexModel, fit_model
from flexstate.config import DecisionConfig, FeatureConfig, FlexConfig, ModelConfig
from flexstate.data import write_video as _write_video
from flexstate.flexmethod import FlexMethodModel
from flexstate.persist import save_model

__all__ = ["ACTIONS", "SHAPE", "TINY_CONFIG", "TINY_FLEX", "ellipse_sequence", "write_video",
           "train_tiny_model", "train_tiny_flex_model"]

ACTIONS = ("heighten", "widen")
SHAPE = (64, 64)
TINY_CONFIG = ModelConfig(
    stride=2, n_shapemes=8, n_components=3, n_states=4, pseudo_count=0.5,
    kmeans_max_samples=20_000,
    features=FeatureConfig(n_keypoints=32, min_edge_points=16),
    decision=DecisionConfig(threshold=0.9, k=3, min_frames=4),
)


TINY_FLEX = FlexConfig(stride=2, n_folds=6, min_frames=4, evidence_penalty=1.0)


def ellipse_sequence(action: str, n_frames: int = 40, seed: int = 0,
                     shape: tuple[int, int] = SHAPE) -> np.ndarray:
    """(n_frames, H, W) uint8: a filled grey ellipse on black deforming as ``action`` says."""
    if action not in ACTIONS:
        raise ValueError(f"action={action!r}: one of {ACTIONS}")
    rng = np.random.default_rng(seed)
    H, W = shape
    out = np.zeros((n_frames, H, W), np.uint8)
    r0 = min(H, W) * 0.18
    grow = min(H, W) * 0.22
    for t in range(n_frames):
        s = t / max(n_frames - 1, 1)
        a = r0 + grow * s + rng.normal(0, 0.4)   # the axis that grows
        b = r0 - 0.35 * r0 * s + rng.normal(0, 0.4)
        ax = (a, b) if action == "widen" else (b, a)
        centre = (int(W / 2 + rng.integers(-2, 3)), int(H / 2 + rng.integers(-2, 3)))
        cv2.ellipse(out[t], centre, (max(int(ax[0]), 2), max(int(ax[1]), 2)),
                    float(rng.normal(0, 3)), 0, 360, 200, -1)
    return out


def write_video(path: str | Path, frames: np.ndarray, fps: float = 100.0) -> Path:
    """Lossless FFV1 video (the core's writer), at 100 fps unless told otherwise."""
    return _write_video(path, frames, fps)


def train_sequences(n_per_action: int = 4, n_frames: int = 40, seed: int = 100
                    ) -> tuple[list[np.ndarray], list[str]]:
    seqs, labels = [], []
    for i in range(n_per_action):
        for action in ACTIONS:
            seqs.append(ellipse_sequence(action, n_frames, seed=seed + 2 * i + ACTIONS.index(action)))
            labels.append(action)
    return seqs, labels


def train_tiny_model(path: str | Path | None = None, config: ModelConfig = TINY_CONFIG) -> FlexModel:
    """Fit the tiny model on strided synthetic sequences; save it to ``path`` if given."""
    seqs, labels = train_sequences()
    strided = [s[:: config.stride] for s in seqs]
    model = fit_model(strided, labels, config)
    if path is not None:
        save_model(model, path)
    return model


def train_tiny_flex_model(path: str | Path | None = None, config: FlexConfig = TINY_FLEX) -> FlexMethodModel:
    """The same data, flexstate's own method; saved to ``path`` if given."""
    seqs, labels = train_sequences(n_per_action=6)
    model = FlexMethodModel.fit([s[:: config.stride] for s in seqs], labels, config,
                                meta={"frame_shape": list(SHAPE)})
    if path is not None:
        save_model(model, path)
    return model
