"""What a scene looked like before anything moved, and whether a new one lies among the known
(flexstate's own method; not in the paper).

A read-out fitted in one lab reads numbers (where the object is, how large, how it moves, as
fractions of the image; masks against an absolute grey-level threshold) that another camera
pose, lens, light or cloth changes, and the per-frame novelty (``flexstate.methods.flex.readout``)
does not see it: a model run on another simulator setup fired early, confidently and often
wrongly (docs/scene.md, *Across simulator setups*).

So the model keeps, for each training episode, ``N_FEATURES`` cheap numbers of the episode's
first frame (the 64 x 64 reduction the silhouette tracker takes as its reference, before the
object moves): the light of the room, the object at rest (largest connected part of the
Otsu minority class: its contrast to the rest, size, place, spread) and the texture and
sharpness of the image (lens blur, background). A new episode's scene is *novel* when its
standardised nearest-neighbour distance to the known scenes (the largest of the per-number
standardised differences: one thing shifted is enough; an RMS over the ten numbers diluted a
darker cloth to within the threshold, docs/scene.md) exceeds a threshold taken from
the known scenes' own leave-one-out distances (``margin`` times their largest: for
exchangeable scenes a new one exceeds the largest of N leave-one-out distances with
probability at most 1 / (N + 1), the conformal argument, before the margin). Each number is
scaled by the known scenes' spread, never below a floor (``TOLERANCE``): a shift smaller than
the floor is measurement noise, not another lab.

Pure numpy/OpenCV; one call per episode (its cost: docs/performance.md, *Performance now*).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["FEATURES", "N_FEATURES", "TOLERANCE", "MARGIN", "MIN_THRESHOLD", "MAX_KNOWN", "scene_features", "SceneModel",
           "nearest_distances", "leave_one_out_distances", "first_frames_features"]

FEATURES = ("brightness", "spread", "contrast", "area", "cx", "cy", "sx", "sy", "texture", "sharpness")
N_FEATURES = len(FEATURES)
# The floor of each number's scale (fractions of the grey range or of the image side): what
# one lab's episodes differ by (camera shake, noise, where the cloth hangs), from the
# simulator (docs/scene.md, *What the model keeps and checks*); the room's light twice that,
# as the read-out takes a darker room in its stride where the object's contrast holds (the
# contrast is checked on its own: docs/scene.md, *The room's light*).
TOLERANCE = np.array([0.06, 0.04, 0.03, 0.02, 0.03, 0.03, 0.015, 0.015, 0.01, 0.01])
MARGIN = 1.5           # the threshold is this times the largest leave-one-out distance ...
MIN_THRESHOLD = 2.0    # ... and never below two floors in any one number
# At most this many known scenes: the first HEAD (the trained ones, as a rule) always stay,
# then the newest (a daemon that learns for months must not grow its model without bound).
MAX_KNOWN = 2048
HEAD = 512


def scene_features(small: np.ndarray) -> np.ndarray:
    """(S, S) uint8 first frame (the silhouette tracker's 64 x 64 reduction) -> (N_FEATURES,)
    float64: brightness (mean), spread (std), object contrast (object mean - rest mean, signed),
    object area, centroid (x, y) and spread (x, y) as fractions of the side, the rest's
    texture (std) and the image's sharpness (mean |Laplacian|); grey values as fractions of 255.

    The object at rest is the largest connected part of the smaller of Otsu's two classes (a
    cloth fills less of the view than the room; without the connected part, darker wall
    panels join it: docs/scene.md, *Attempts*). OpenCV reductions with masks throughout
    (cheaper than numpy masking: docs/performance.md, *Small costs behind choices in the code*).

    >>> f = np.full((64, 64), 50, np.uint8); f[20:40, 24:40] = 200
    >>> np.round(scene_features(f)[[2, 3, 4, 5]], 3).tolist()
    [0.588, 0.078, 0.492, 0.461]
    """
    g = np.ascontiguousarray(small, dtype=np.uint8)
    n = g.shape[0]
    mean, std = cv2.meanStdDev(g)
    _, cls = cv2.threshold(g, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    if cv2.countNonZero(cls) * 2 > cls.size:
        cls = 1 - cls
    count, labels = cv2.connectedComponents(cls, connectivity=8, ltype=cv2.CV_16U)
    out = np.zeros(N_FEATURES)
    out[0], out[1] = mean[0, 0] / 255.0, std[0, 0] / 255.0
    out[4:6] = 0.5
    if count > 1:
        k = 1 + int(np.argmax(np.bincount(labels.ravel(), minlength=count)[1:]))
        obj = (labels == k).view(np.uint8)                  # 0/1: moments' fast path
        mo = cv2.moments(obj)
        a = mo["m00"]
        vo = cv2.mean(g, mask=obj)[0]
        if a < obj.size:
            rm, rs = cv2.meanStdDev(g, mask=1 - obj)
        else:
            rm, rs = np.array([[vo]]), np.zeros((1, 1))
        out[2] = (vo - rm[0, 0]) / 255.0
        out[3] = a / obj.size
        out[4], out[5] = mo["m10"] / a / n, mo["m01"] / a / n
        out[6], out[7] = np.sqrt(max(mo["mu20"] / a, 0.0)) / n, np.sqrt(max(mo["mu02"] / a, 0.0)) / n
        out[8] = rs[0, 0] / 255.0
    lap = cv2.Laplacian(g, cv2.CV_16S, borderType=cv2.BORDER_REPLICATE)
    out[9] = cv2.mean(cv2.convertScaleAbs(lap))[0] / 255.0
    return out


def first_frames_features(first: np.ndarray) -> np.ndarray:
    """A whole (T, H, W) uint8 sequence (or its first frame (H, W)) -> the scene features of
    its first frame, reduced as the silhouette tracker reduces it."""
    from flexstate.methods.flex.silhouette import reduce_frame

    f = np.asarray(first)
    return scene_features(reduce_frame(f[0] if f.ndim == 3 else f))


def nearest_distances(X: np.ndarray, Q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(M,) the standardised distance of each query row of Q (M, d) to its nearest row of X
    (N, d): ``min_i max_k |Q_k - X_ik| / scale_k``."""
    if not len(X):
        return np.full(len(Q), np.inf)
    return (np.abs(Q[:, None, :] - X[None, :, :]) / scale).max(2).min(1)


def leave_one_out_distances(X: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N,) each row's standardised distance to its nearest *other* row (inf with one row).
    In blocks of rows: memory N x 256 x d, not N x N x d."""
    out = np.full(len(X), np.inf)
    if len(X) < 2:
        return out
    for lo in range(0, len(X), 256):
        D = (np.abs(X[lo:lo + 256, None, :] - X[None, :, :]) / scale).max(2)
        idx = np.arange(lo, min(lo + 256, len(X)))
        D[idx - lo, idx] = np.inf
        out[idx] = D.min(1)
    return out


class SceneModel:
    """The known scenes and the novelty test.

    Parameters
    ----------
    margin, min_threshold : the threshold is ``max(min_threshold, margin * max(loo))``.

    Attributes (after ``fit``)
    --------------------------
    X_ : (N, N_FEATURES) known scenes; scale_ : (N_FEATURES,) max(spread, TOLERANCE);
    loo_ : (N,) leave-one-out distances (not kept in the model file); threshold_ : float.

    Example
    -------
    >>> rng = np.random.default_rng(0)
    >>> known = np.array([0.3, 0.1, 0.4, 0.1, 0.5, 0.5, 0.1, 0.1, 0.05, 0.02]) + rng.normal(0, 0.005, (12, 10))
    >>> m = SceneModel().fit(known)
    >>> bool(m.is_novel(known[0] + 0.003)), bool(m.is_novel(known[0] + np.r_[0, 0, -0.2, [0] * 7]))
    (False, True)
    """

    def __init__(self, *, margin: float = MARGIN, min_threshold: float = MIN_THRESHOLD) -> None:
        self.margin = float(margin)
        self.min_threshold = float(min_threshold)

    def fit(self, X: np.ndarray) -> SceneModel:
        X = np.asarray(X, dtype=np.float64).reshape(-1, N_FEATURES)
        if len(X) == 0 or not np.all(np.isfinite(X)):
            raise ValueError(f"scene statistics: need at least one finite row, got {X.shape}")
        self.X_ = X
        spread = X.std(0) if len(X) > 1 else np.zeros(N_FEATURES)
        self.scale_ = np.maximum(spread, TOLERANCE)
        self.loo_ = leave_one_out_distances(X, self.scale_)
        finite = self.loo_[np.isfinite(self.loo_)]
        self.threshold_ = max(self.min_threshold, self.margin * float(finite.max()) if finite.size else 0.0)
        return self

    def added(self, rows: Sequence[np.ndarray] | np.ndarray) -> SceneModel:
        """A new model that also knows ``rows`` (this one is unchanged); beyond MAX_KNOWN the
        oldest after the first HEAD are forgotten."""
        R = np.asarray(rows, dtype=np.float64).reshape(-1, N_FEATURES)
        X = np.concatenate([self.X_, R])
        if len(X) > MAX_KNOWN:
            X = np.concatenate([X[:HEAD], X[len(X) - (MAX_KNOWN - HEAD):]])
        return SceneModel(margin=self.margin, min_threshold=self.min_threshold).fit(X)

    def distance(self, x: np.ndarray) -> float:
        """The standardised distance of one scene (N_FEATURES,) to its nearest known scene."""
        return float(nearest_distances(self.X_, np.asarray(x, dtype=np.float64)[None], self.scale_)[0])

    def is_novel(self, x: np.ndarray) -> bool:
        return bool(self.distance(x) > self.threshold_)

    # -- the model file -------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The known scenes, their scale and the threshold as fitted (loading does not refit:
        a daemon swapping in a refitted model must not spend its frames' time on it)."""
        return {"scene.known": self.X_, "scene.scale": self.scale_,
                "scene.params": np.array([self.margin, self.min_threshold, self.threshold_])}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SceneModel | None:
        """The inverse of ``to_arrays``; None for a model file without scene statistics."""
        if "scene.known" not in arrays:
            return None
        X, scale, p = arrays["scene.known"], arrays.get("scene.scale"), arrays.get("scene.params")
        if (X.ndim != 2 or X.shape[1] != N_FEATURES or len(X) == 0 or p is None or p.shape != (3,)
                or scale is None or scale.shape != (N_FEATURES,) or np.any(scale <= 0)):
            raise ValueError(f"scene statistics have shape {X.shape}, need (N >= 1, {N_FEATURES}), a positive "
                             f"scale of {N_FEATURES} and three parameters")
        m = cls(margin=float(p[0]), min_threshold=float(p[1]))
        m.X_, m.scale_, m.threshold_ = X, scale, float(p[2])
        return m
