"""Synthetic episodes for flexstate's own method: an object moving on a textured background.

``up`` and ``down``: a bright square rests at a random place for a random while (nothing
tells the actions apart), then moves up or down; ``make_novel``: an action no model here is
trained on (a large dark bar sweeping sideways over a bright frame). The background is a
fixed smooth texture per episode, so a method must see the object, not the room.
"""

from __future__ import annotations

import cv2
import numpy as np

MOTIONS = ("down", "up")


def texture(rng: np.random.Generator, size: int, lo: int, hi: int) -> np.ndarray:
    """A smooth random grey texture in [lo, hi]."""
    t = cv2.GaussianBlur(rng.uniform(0, 1, (size, size)).astype(np.float32), (0, 0), 2.0)
    t = (t - t.min()) / (np.ptp(t) + 1e-9)
    return (lo + (hi - lo) * t).astype(np.uint8)


def square_path(action: str, rng: np.random.Generator, n_frames: int, size: int):
    """Per-frame (x, y) of the square's top-left corner and its side."""
    side = int(rng.integers(8, 12))
    x0 = rng.uniform(size * 0.3, size * 0.6)
    y0 = rng.uniform(size * 0.35, size * 0.5)
    start = int(rng.integers(4, 9))
    speed = rng.uniform(0.6, 1.0) * (-1 if action == "up" else 1)
    t = np.arange(n_frames)
    y = y0 + speed * np.clip(t - start, 0, None)
    x = x0 + 0.1 * np.sin(t / 3.0)
    return x, y, side


def _noisy(f: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    if noise <= 0:
        return f
    return np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8)


def make_motion(action: str, rng: np.random.Generator, n_frames: int = 30, size: int = 64,
                noise: float = 3.0) -> np.ndarray:
    """(n_frames, size, size) uint8 frames of one ``up`` or ``down`` episode, with Gaussian
    sensor noise of ``noise`` grey levels."""
    bg = texture(rng, size, 20, 70)
    x, y, side = square_path(action, rng, n_frames, size)
    out = np.empty((n_frames, size, size), np.uint8)
    for i in range(n_frames):
        f = bg.copy()
        xi, yi = int(round(x[i])), int(round(y[i]))
        f[max(yi, 0):max(yi + side, 0), max(xi, 0):max(xi + side, 0)] = 210
        out[i] = _noisy(f, rng, noise)
    return out


def make_novel(rng: np.random.Generator, n_frames: int = 30, size: int = 64, noise: float = 3.0) -> np.ndarray:
    """An unseen action: a tall dark bar sweeping fast across a bright textured frame."""
    bg = texture(rng, size, 150, 230)
    out = np.empty((n_frames, size, size), np.uint8)
    width = int(rng.integers(14, 20))
    for i in range(n_frames):
        f = bg.copy()
        x = int(round(i * (size - width) / (n_frames - 1)))
        f[2:size - 2, x:x + width] = 10
        out[i] = _noisy(f, rng, noise)
    return out
