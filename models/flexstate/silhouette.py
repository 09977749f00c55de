"""Where the object is, how large and how elongated: silhouette numbers per frame (flexstate's
own method, stages 1 and 2; not in the paper).

Shape contexts are translation- and scale-invariant by design and are taken on every edge in
view, the background's included; what decides a fold (where the cloth is, how large it is,
how it moves) is exactly what they throw away. Here each frame is reduced to a 64 x 64 grey
image and two object masks are taken against backgrounds learnt causally from the episode's
own frames:

- ``change``: pixels that differ from the episode's first frame by more than ``threshold``
  grey levels (anything that moved, whatever its polarity; the first frame's object leaves
  a ghost where it was, which is the same for every frame and cancels in the velocities);
- ``bright`` (or ``dark``): pixels brighter (darker) than the darkest (brightest) value the
  pixel has shown so far in the episode: an object brighter than what it passes over, found
  wherever it has been somewhere else before. Which polarity a model uses is chosen at
  training by cross-validation (``flexstate.flexmethod``).

Of each mask: area, centroid (x, y), spread (x, y), log elongation and orientation (two
components), from its image moments: 8 numbers, so ``N_FEATURES = 16`` per frame. Cost
measured on one core (bench/run.py, ``silhouette``): about 25 us a 256 x 256 frame.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["SIZE", "N_PER_MASK", "POLARITIES", "SilhouetteTracker", "mask_moments", "sequence_silhouettes"]

SIZE = 64            # frames are reduced to SIZE x SIZE (INTER_AREA) before masking
N_PER_MASK = 8
POLARITIES = ("bright", "dark")


def mask_moments(mask: np.ndarray) -> np.ndarray:
    """(SIZE, SIZE) 0/1 float32 mask -> (8,) area, cx, cy, sx, sy, log elongation, cos2θ, sin2θ.

    Positions and spreads are fractions of the image side; an empty mask gives area 0 and
    the image centre. Orientation is that of the second moments' main axis, weighted by how
    elongated the mask is (so a round blob has none).

    >>> m = np.zeros((64, 64), np.float32); m[10:20, 30:34] = 1
    >>> np.round(mask_moments(m)[:3], 3).tolist()
    [0.01, 0.5, 0.227]
    """
    mo = cv2.moments(mask, binaryImage=False)
    n = mask.shape[0]
    a = mo["m00"]
    if a < 1.0:
        return np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    mu20, mu02, mu11 = mo["mu20"] / a, mo["mu02"] / a, mo["mu11"] / a
    tr = mu20 + mu02
    half_diff = np.hypot((mu20 - mu02) / 2.0, mu11)
    l1, l2 = tr / 2.0 + half_diff, max(tr / 2.0 - half_diff, 1e-3)
    return np.array([
        a / (n * n), mo["m10"] / a / n, mo["m01"] / a / n,
        np.sqrt(mu20) / n, np.sqrt(mu02) / n, np.log((l1 + 1e-3) / l2),
        (mu20 - mu02) / (tr + 1e-9), 2.0 * mu11 / (tr + 1e-9),
    ])


class SilhouetteTracker:
    """The causal background of one episode and the silhouette numbers of its frames.

    Parameters
    ----------
    polarity : "bright" or "dark", the running-extreme mask's polarity.
    threshold : grey levels a pixel must differ by to count as object.

    ``update(frames)`` takes (B, H, W) uint8 frames in order and returns (B, 16) float64; the
    first frame of an episode becomes its reference. ``reset()`` starts a new episode.
    """

    def __init__(self, *, polarity: str = "bright", threshold: float = 12.0) -> None:
        if polarity not in POLARITIES:
            raise ValueError(f"polarity={polarity!r}: choose one of {POLARITIES}")
        self.polarity = polarity
        self.threshold = float(threshold)
        self._small = np.empty((SIZE, SIZE), np.float32)
        self._diff = np.empty((SIZE, SIZE), np.float32)
        self._mask = np.empty((SIZE, SIZE), np.float32)
        self.reset()

    def reset(self) -> None:
        self._first: np.ndarray | None = None
        self._extreme: np.ndarray | None = None

    def update(self, frames: np.ndarray) -> np.ndarray:
        out = np.empty((len(frames), 2 * N_PER_MASK))
        small, diff, mask, thr = self._small, self._diff, self._mask, self.threshold
        for i, frame in enumerate(frames):
            np.copyto(small, cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_AREA))
            if self._first is None:
                self._first = small.copy()
                self._extreme = small.copy()
            cv2.absdiff(small, self._first, dst=diff)
            np.greater(diff, thr, out=mask, casting="unsafe")
            out[i, :N_PER_MASK] = mask_moments(mask)
            if self.polarity == "bright":
                np.minimum(self._extreme, small, out=self._extreme)
                np.subtract(small, self._extreme, out=diff)
            else:
                np.maximum(self._extreme, small, out=self._extreme)
                np.subtract(self._extreme, small, out=diff)
            np.greater(diff, thr, out=mask, casting="unsafe")
            out[i, N_PER_MASK:] = mask_moments(mask)
        return out

    def mask_images(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two masks the last ``update`` would give for ``frame`` (for a live view)."""
        np.copyto(self._small, cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_AREA))
        first = self._first if self._first is not None else self._small
        ext = self._extreme if self._extreme is not None else self._small
        change = np.abs(self._small - first) > self.threshold
        obj = (self._small - ext if self.polarity == "bright" else ext - self._small) > self.threshold
        return change, obj


def sequence_silhouettes(frames: np.ndarray, polarity: str = "bright", threshold: float = 12.0) -> np.ndarray:
    """(T, H, W) uint8 frames of one episode -> (T, 16) silhouette numbers."""
    return SilhouetteTracker(polarity=polarity, threshold=threshold).update(frames)
