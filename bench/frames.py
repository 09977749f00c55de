"""Cloth-like benchmark frames: smooth filled shapes with fold lines, texture and sensor noise.

Each frame is a closed smooth contour (a few low Fourier harmonics of the radius) filled with
a textured grey level, with two or three darker fold lines across it, on a textured
background, blurred a little and with Gaussian sensor noise: about 500-1500 Canny edge pixels
at 256 x 256, like the paper's cloth images. Two actions morph the shape in a different
temporal order (the same shapes visited in a different order), so a model trained on them is
a real two-action model of the benchmark's size.

The simulator (``flexstate.sim``) renders physically simulated cloth; these frames are
cheaper to make and do not depend on it, which is what a timing benchmark needs.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flexstate.io.data import write_video

__all__ = ["ACTIONS", "cloth_frame", "cloth_sequence", "cloth_frames", "write_dataset"]

ACTIONS = ("success", "failure")
_N_HARM = 5


def _texture(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    small = rng.random((cells, cells)).astype(np.float32)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)


def cloth_frame(coeffs: np.ndarray, phases: np.ndarray, folds: np.ndarray, size: int,
                rng: np.random.Generator, background: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """One ``(size, size)`` uint8 frame.

    coeffs, phases : (_N_HARM,) relative radius harmonics; folds : (n, 4) fold-line end
    points in units of the shape radius around its centre.
    """
    ang = np.linspace(0.0, 2 * np.pi, 256, endpoint=False)
    k = np.arange(1, _N_HARM + 1)[:, None]
    r = 0.30 * size * (1.0 + (coeffs[:, None] * np.cos(k * ang + phases[:, None])).sum(0))
    c = np.array([size / 2, size / 2]) + rng.normal(0.0, 0.01 * size, 2)
    poly = np.stack([c[0] + r * np.cos(ang), c[1] + 0.8 * r * np.sin(ang)], 1)
    img = background.copy()
    mask = np.zeros((size, size), np.uint8)
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 255, lineType=cv2.LINE_AA, shift=4)
    cloth = 150.0 + 50.0 * texture
    a = mask.astype(np.float32) / 255.0
    img = img * (1.0 - a) + cloth * a
    scale = 0.30 * size
    for x0, y0, x1, y1 in folds:
        p0 = (int(c[0] + x0 * scale), int(c[1] + y0 * scale))
        p1 = (int(c[0] + x1 * scale), int(c[1] + y1 * scale))
        cv2.line(img, p0, p1, 105.0, max(2, size // 96), cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (3, 3), 0)
    img += rng.normal(0.0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def cloth_sequence(action: str, n_frames: int, size: int = 256, seed: int = 0) -> np.ndarray:
    """``(n_frames, size, size)`` uint8: the shape morphs from A to B to C ("success") or
    from C to B to A ("failure"), at a per-sequence pace, with per-frame jitter."""
    if action not in ACTIONS:
        raise ValueError(f"action must be one of {ACTIONS}, got {action!r}")
    rng = np.random.default_rng(seed)
    shape_rng = np.random.default_rng(12345)            # the same key shapes for every sequence
    keys = [(shape_rng.normal(0.0, 0.14, _N_HARM) / np.arange(1, _N_HARM + 1),
             shape_rng.uniform(0, 2 * np.pi, _N_HARM),
             shape_rng.uniform(-0.8, 0.8, (3, 4))) for _ in range(3)]
    if action == "failure":
        keys = keys[::-1]
    background = 35.0 + 20.0 * _texture(rng, size, 6)
    texture = _texture(rng, size, 24)
    pace = rng.uniform(0.8, 1.2)
    out = np.empty((n_frames, size, size), np.uint8)
    for t in range(n_frames):
        u = min(1.0, pace * t / max(n_frames - 1, 1)) * 2.0    # 0..2 through the key shapes
        i = min(int(u), 1)
        w = u - i
        coeffs = (1 - w) * keys[i][0] + w * keys[i + 1][0] + rng.normal(0, 0.004, _N_HARM)
        phases = (1 - w) * keys[i][1] + w * keys[i + 1][1]
        folds = (1 - w) * keys[i][2] + w * keys[i + 1][2]
        out[t] = cloth_frame(coeffs, phases, folds, size, rng, background, texture)
    return out


def cloth_frames(n_frames: int, size: int = 256, seed: int = 0) -> np.ndarray:
    """``n_frames`` frames from sequences of both actions, interleaved."""
    half = (n_frames + 1) // 2
    a = cloth_sequence(ACTIONS[0], half, size, seed)
    b = cloth_sequence(ACTIONS[1], half, size, seed + 1)
    return np.stack([a, b], 1).reshape(-1, size, size)[:n_frames]


def write_dataset(root: Path, n_per_action: int, n_frames: int, size: int = 256,
                  seed: int = 0) -> Path:
    """DATA/<action>/seqNN.avi (lossless FFV1, grey) for ``flexstate train``."""
    for ai, action in enumerate(ACTIONS):
        d = Path(root) / action
        d.mkdir(parents=True, exist_ok=True)
        for i in range(n_per_action):
            frames = cloth_sequence(action, n_frames, size, seed + 1000 * ai + i)
            write_video(d / f"seq{i:02d}.avi", frames, 1000.0)
    return Path(root)
