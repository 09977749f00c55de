"""Writing simulated sequences: lossless grey video files and a contact sheet.

Videos are AVI with the FFV1 codec (lossless): the frames read back through OpenCV are
bit-identical to the frames written, which is checked by the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from flexstate.errors import DatasetError
from flexstate.io.data import write_video  # the dataset format lives in one place

__all__ = ["VIDEO_SUFFIX", "write_video", "pick_frames", "contact_sheet", "write_contact_sheet"]


VIDEO_SUFFIX = ".avi"


def pick_frames(n_frames: int, n_columns: int = 8) -> np.ndarray:
    """Indices of ``n_columns`` frames evenly spaced over a sequence, first and last included."""
    return np.linspace(0, n_frames - 1, n_columns).round().astype(int)


def contact_sheet(rows: Sequence[tuple[str, np.ndarray, np.ndarray]], tile: int = 128) -> np.ndarray:
    """A grey image with one row per ``(caption, frames (K, H, W), frame_numbers (K,))``,
    each frame scaled to ``tile`` pixels with its frame number on it."""
    pad = 18
    n_columns = max(len(r[1]) for r in rows)
    sheet = np.full((len(rows) * (tile + pad), n_columns * tile), 255, dtype=np.uint8)
    for r, (caption, frames, numbers) in enumerate(rows):
        y0 = r * (tile + pad)
        cv2.putText(sheet, caption, (4, y0 + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 0, 1, cv2.LINE_AA)
        for c, (frame, k) in enumerate(zip(frames, numbers, strict=True)):
            img = cv2.resize(frame, (tile, tile), interpolation=cv2.INTER_AREA)
            cv2.putText(img, str(int(k)), (3, tile - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.35, 255, 1, cv2.LINE_AA)
            sheet[y0 + pad:y0 + pad + tile, c * tile:(c + 1) * tile] = img
    return sheet


def write_contact_sheet(path: str | Path, rows: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> None:
    """Write :func:`contact_sheet` of ``rows`` as a PNG."""
    items = list(rows)
    if not items:
        raise DatasetError(f"{path}: nothing to put on the contact sheet")
    if not cv2.imwrite(str(path), contact_sheet(items)):
        raise DatasetError(f"{path}: could not write the contact sheet")
