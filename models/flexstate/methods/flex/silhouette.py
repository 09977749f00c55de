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
  training by cross-validation (``flexstate.methods.flex.flexmethod``).

Of each mask: area, centroid (x, y), spread (x, y), log elongation and orientation (two
components), from its image moments: 8 numbers, so ``N_FEATURES = 16`` per frame. Cost:
``bench/run.py --only flex`` (docs/performance.md, *Performance now*).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["SIZE", "N_PER_MASK", "POLARITIES", "SilhouetteTracker", "mask_moments", "reduce_frame", "sequence_silhouettes"]

SIZE = 64            # frames are reduced to SIZE x SIZE (means, ``reduce_frame``) before masking
N_PER_MASK = 8
POLARITIES = ("bright", "dark")


def reduce_frame(frame: np.ndarray) -> np.ndarray:
    """(H, W) uint8 -> (SIZE, SIZE) uint8 means (INTER_AREA), by exact halvings first.

    OpenCV's INTER_AREA has a fast path for a factor of 2 and none for 4, so two halvings
    are several times faster than one call (docs/performance.md, *Small costs behind choices
    in the code*). The result is the same 4 x 4 means up to one grey level of double
    rounding (``tests/models/test_silhouette.py`` checks both against a plain numpy mean).
    """
    h, w = frame.shape[:2]
    # only where every step is an integer factor (OpenCV's fractional area weights differ)
    while h >= 4 * SIZE and w >= 4 * SIZE and h % (2 * SIZE) == 0 and w % (2 * SIZE) == 0:
        h, w = h // 2, w // 2
        frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
    return cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_AREA)


def mask_moments(mask: np.ndarray) -> np.ndarray:
    """(SIZE, SIZE) 0/1 mask (uint8 or float32) -> (8,) area, cx, cy, sx, sy, log
    elongation, cos2θ, sin2θ.

    Positions and spreads are fractions of the image side; an empty mask gives area 0 and
    the image centre. Orientation is that of the second moments' main axis, weighted by how
    elongated the mask is (so a round blob has none). Scalars in ``math``: numpy's scalar
    arithmetic cost about as much as the moments themselves.

    >>> m = np.zeros((64, 64), np.uint8); m[10:20, 30:34] = 1
    >>> np.round(mask_moments(m)[:3], 3).tolist()
    [0.01, 0.492, 0.227]
    """
    mo = cv2.moments(mask)   # a 0/1 mask: the same moments as binaryImage=True, and cheaper
    n = mask.shape[0]
    a = mo["m00"]
    if a < 1.0:
        return np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    mu20, mu02, mu11 = mo["mu20"] / a, mo["mu02"] / a, mo["mu11"] / a
    tr = mu20 + mu02
    half_diff = math.hypot((mu20 - mu02) / 2.0, mu11)
    l1, l2 = tr / 2.0 + half_diff, max(tr / 2.0 - half_diff, 1e-3)
    return np.array([
        a / (n * n), mo["m10"] / a / n, mo["m01"] / a / n,
        math.sqrt(max(mu20, 0.0)) / n, math.sqrt(max(mu02, 0.0)) / n, math.log((l1 + 1e-3) / l2),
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
    Everything runs on the 64 x 64 uint8 reduction with OpenCV's saturating arithmetic (the
    reduction of uint8 frames is integral, so this equals the float computation exactly).
    """

    def __init__(self, *, polarity: str = "bright", threshold: float = 12.0) -> None:
        if polarity not in POLARITIES:
            raise ValueError(f"polarity={polarity!r}: choose one of {POLARITIES}")
        self.polarity = polarity
        self.threshold = float(threshold)
        # uint8 differences d are integers: d > threshold  <=>  d > floor(threshold)
        self._thr = float(math.floor(self.threshold))
        self._diff = np.empty((SIZE, SIZE), np.uint8)
        self._mask = np.empty((SIZE, SIZE), np.uint8)
        self.reset()

    def reset(self) -> None:
        self._first: np.ndarray | None = None
        self._extreme: np.ndarray | None = None

    def _small(self, frame: np.ndarray) -> np.ndarray:
        return reduce_frame(frame)

    def update(self, frames: np.ndarray) -> np.ndarray:
        out = np.empty((len(frames), 2 * N_PER_MASK))
        diff, mask, thr = self._diff, self._mask, self._thr
        for i, frame in enumerate(frames):
            small = self._small(frame)
            if self._first is None:
                self._first = small.copy()
                self._extreme = small.copy()
            cv2.absdiff(small, self._first, dst=diff)
            cv2.threshold(diff, thr, 1, cv2.THRESH_BINARY, dst=mask)
            out[i, :N_PER_MASK] = mask_moments(mask)
            if self.polarity == "bright":
                cv2.min(self._extreme, small, dst=self._extreme)
                cv2.subtract(small, self._extreme, dst=diff)
            else:
                cv2.max(self._extreme, small, dst=self._extreme)
                cv2.subtract(self._extreme, small, dst=diff)
            cv2.threshold(diff, thr, 1, cv2.THRESH_BINARY, dst=mask)
            out[i, N_PER_MASK:] = mask_moments(mask)
        return out

    def mask_images(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two masks (bool, SIZE x SIZE) ``frame`` gives against the current background
        (for a live view)."""
        small = self._small(frame).astype(np.int16)
        first = self._first.astype(np.int16) if self._first is not None else small
        ext = self._extreme.astype(np.int16) if self._extreme is not None else small
        change = np.abs(small - first) > self.threshold
        obj = (small - ext if self.polarity == "bright" else ext - small) > self.threshold
        return change, obj


def sequence_silhouettes(frames: np.ndarray, polarity: str = "bright", threshold: float = 12.0) -> np.ndarray:
    """(T, H, W) uint8 frames of one episode -> (T, 16) silhouette numbers."""
    return SilhouetteTracker(polarity=polarity, threshold=threshold).update(frames)
