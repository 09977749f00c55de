"""Small synthetic datasets written as real video files, for tests.

Two actions that visit the *same* shapes in a different temporal order (the paper's point:
the information is in the transitions): ``tri_to_square`` shows a triangle, then a square;
``square_to_tri`` the reverse. Pose, size and the switch time are randomised per sequence.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flexstate.data import write_video

ACTIONS = ("square_to_tri", "tri_to_square")


def _polygon(n_sides: int, center, radius: float, angle: float) -> np.ndarray:
    a = angle + np.arange(n_sides) * 2 * np.pi / n_sides
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1).astype(np.int32)


def make_sequence(action: str, rng: np.random.Generator, n_frames: int = 60, size: int = 96) -> np.ndarray:
    """(n_frames, size, size) uint8 frames of one sequence."""
    first, second = (3, 4) if action == "tri_to_square" else (4, 3)
    switch = int(n_frames * rng.uniform(0.4, 0.6))
    cx, cy = size / 2 + rng.uniform(-6, 6, 2)
    radius = size * rng.uniform(0.25, 0.35)
    angle = rng.uniform(0, 0.3)
    out = np.empty((n_frames, size, size), np.uint8)
    for t in range(n_frames):
        img = np.full((size, size), 40, np.uint8)
        sides = first if t < switch else second
        r = radius * (1 + 0.05 * np.sin(t / 5))
        cv2.fillPoly(img, [_polygon(sides, (cx, cy), r, angle + 0.01 * t)], 210)
        out[t] = img
    return out


def write_dataset(root: Path, n_per_action: int = 4, n_frames: int = 60, size: int = 96,
                  seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for action in ACTIONS:
        for i in range(n_per_action):
            write_video(root / action / f"seq{i:02d}.avi", make_sequence(action, rng, n_frames, size), 30.0)
    return root
