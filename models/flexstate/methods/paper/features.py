"""Per-frame features (docs/method.md, steps 1-3): edges -> key points -> shape contexts.

Two implementations of the shape contexts, kept side by side on purpose:

- ``shape_contexts`` is the plain reference, straight from the definition: all pairwise
  differences, ``sqrt``, ``arctan2``, ``searchsorted``, ``bincount``.
- ``shape_contexts_fast`` (used by ``frame_features``) gives bit-identical counts for key
  points on the pixel grid, which is what frames give: with integer coordinates every
  difference ``p_j - p_i`` is one of a finite set of integer vectors, so its length and its
  angular bin come from lookup tables (built once per table size by the reference's own
  arithmetic), and the radial bin is a comparison of the length against per-frame ring
  thresholds (the exact float32 values at which the reference's ``dist / mean`` crosses a
  ring edge). No sqrt, arctan2 or searchsorted per pair, and frames go through in chunks
  whose temporaries stay in the L2 cache. With numba installed (``flexstate[fast]``) one
  compiled kernel does the same per frame; see ``flexstate.accel``.

Everything after the edge detector is batched over frames.
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from flexstate import accel
from flexstate.config import FeatureConfig

__all__ = [
    "edge_map",
    "edge_points",
    "edge_indices",
    "key_point_indices",
    "key_points",
    "radial_edges",
    "frame_edge_indices",
    "canny_threshold",
    "shape_contexts",
    "shape_contexts_fast",
    "ring_thresholds",
    "frame_key_points",
    "frame_features",
    "frame_features_reference",
]

# Frames per pass of the numpy fast path: (16, 128, 128) temporaries are 1-2 MB, inside L2.
_CHUNK = 16
# Lookup tables cover differences up to this many pixels (frames up to 1024 x 1024); beyond
# it the fast path falls back to the reference.
_MAX_HALF = 1024


def edge_map(frame: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Canny edges of one ``(H, W)`` uint8 frame, as a uint8 mask (255 = edge).

    Without hysteresis (the paper's choice) both thresholds equal ``canny_high``: a pixel is
    an edge iff its non-maximum-suppressed gradient exceeds it, with no weak-edge tracing.
    """
    low = cfg.canny_low if cfg.hysteresis else cfg.canny_high
    return cv2.Canny(_blur(frame, cfg), low, cfg.canny_high, L2gradient=True)


def _blur(frame: np.ndarray, cfg: FeatureConfig, dst: np.ndarray | None = None) -> np.ndarray:
    """The Gaussian blur before the edge detector (none when ``blur_ksize`` is 0); the one
    place for it, so both edge paths see the same image."""
    if not cfg.blur_ksize:
        return frame
    return cv2.GaussianBlur(frame, (cfg.blur_ksize, cfg.blur_ksize), 0, dst=dst)


def canny_threshold(cfg: FeatureConfig) -> int:
    """The integer that cv2.Canny (L2 gradient) compares squared magnitudes against."""
    t = min(32767.0, float(cfg.canny_high))
    return int(np.floor(t * t)) if t > 0 else int(np.floor(t))


class _EdgeBuffers:
    """Per-thread scratch arrays of the compiled edge path for one frame shape: reused, so a
    frame does not pay fresh pages for its temporaries (docs/performance.md, *Small costs
    behind choices in the code*)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        H, W = shape
        self.shape = shape
        self.blur = np.empty((H, W), np.uint8)
        self.dx = np.empty((H, W), np.int16)
        self.dy = np.empty((H, W), np.int16)
        self.mag = np.zeros((H + 2, W + 2), np.int32)   # the kernel keeps the border at zero
        self.idx = np.empty(H * W, np.int64)


_local = threading.local()


def _edge_buffers(shape: tuple[int, int]) -> _EdgeBuffers:
    buf = getattr(_local, "edges", None)
    if buf is None or buf.shape != shape:
        buf = _local.edges = _EdgeBuffers(shape)
    return buf


def frame_edge_indices(frame: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """``edge_indices(edge_map(frame, cfg))``, bit for bit. On the numba backend, without
    hysteresis: OpenCV's blur and Sobel, then one compiled pass for the suppression, the
    threshold and the list (no edge mask, no ``flatnonzero``). The result is a view of a
    per-thread buffer, valid until this thread's next call: copy it to keep it."""
    kernels = accel.kernels()
    if kernels is None or cfg.hysteresis or frame.ndim != 2:
        return edge_indices(edge_map(frame, cfg))
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    b = _edge_buffers(frame.shape)
    img = _blur(frame, cfg, dst=b.blur)
    cv2.Sobel(img, cv2.CV_16S, 1, 0, dst=b.dx, ksize=3, borderType=cv2.BORDER_REPLICATE)
    cv2.Sobel(img, cv2.CV_16S, 0, 1, dst=b.dy, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return b.idx[:kernels.canny_indices(b.dx, b.dy, canny_threshold(cfg), b.mag, b.idx)]


def edge_points(edges: np.ndarray) -> np.ndarray:
    """Edge pixels as ``(n, 2)`` float32 ``(x, y)`` in raster order (the paper's ordered list)."""
    ys, xs = np.nonzero(edges)
    return np.stack([xs, ys], axis=1).astype(np.float32)


def edge_indices(edges: np.ndarray) -> np.ndarray:
    """Flat indices ``y * W + x`` of the edge pixels, in raster order (as ``edge_points``).

    ``nonzero`` on a bool view: much faster than on the uint8 mask itself
    (docs/performance.md, *Small costs behind choices in the code*).
    """
    e = np.ascontiguousarray(edges)
    return np.flatnonzero(e.view(np.bool_) if e.dtype == np.uint8 else e)


def key_point_indices(n_points: int, n_keypoints: int, start: int) -> np.ndarray:
    """Paper Alg. 2: a first index ``start``, then ``M-1`` more evenly spaced through the list."""
    return (start + (np.arange(n_keypoints, dtype=np.int64) * n_points) // n_keypoints) % n_points


def key_points(points: np.ndarray, n_keypoints: int, rng: np.random.Generator) -> np.ndarray:
    """``M`` key points of an ``(n, 2)`` point list from a random start; ``(M, 2)``."""
    start = int(rng.integers(len(points)))
    return points[key_point_indices(len(points), n_keypoints, start)]


def radial_edges(cfg: FeatureConfig) -> np.ndarray:
    """The ``n_r`` log-spaced ring radii (normalised units): bin 0 is ``[0, r_inner)``,
    bin k is ``[edges[k-1], edges[k])``, and ``r >= r_outer`` falls outside. Read-only and
    cached: the daemon would pay ``logspace`` on every batch."""
    return _radial_edges(float(cfg.r_inner), float(cfg.r_outer), int(cfg.n_r))


@functools.lru_cache(maxsize=16)
def _radial_edges(r_inner: float, r_outer: float, n_r: int) -> np.ndarray:
    edges = np.logspace(np.log10(r_inner), np.log10(r_outer), n_r)
    edges.flags.writeable = False
    return edges


def shape_contexts(points: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Log-polar shape contexts (Belongie et al.) of batched key-point sets.

    Parameters
    ----------
    points : ndarray of shape (B, M, 2) or (M, 2)
        Key points ``(x, y)``.

    Returns
    -------
    counts : ndarray of shape (B, M, n_r * n_theta) (or (M, n_bins)), float32
        For key point i, how many other key points fall in each (radial, angular) bin;
        bin index = r_bin * n_theta + theta_bin. Distances are divided by the frame's mean
        pairwise distance (scale invariance); points beyond ``r_outer`` are dropped.

    This is the plain reference; ``shape_contexts_fast`` gives the same counts faster.
    """
    pts = np.asarray(points, dtype=np.float32)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    B, M, _ = pts.shape
    d = pts[:, None, :, :] - pts[:, :, None, :]            # d[b, i, j] = p_j - p_i
    dx, dy = d[..., 0], d[..., 1]
    dist = np.sqrt(dx * dx + dy * dy)
    mean = _mean_distance(dist)
    r = dist / mean[:, None, None]
    r_bin = np.searchsorted(radial_edges(cfg).astype(np.float32), r, side="right")
    t_bin = _angle_bins(dx, dy, cfg.n_theta)
    valid = r_bin < cfg.n_r
    valid &= ~np.eye(M, dtype=bool)[None]
    n_bins = cfg.n_bins
    flat = (np.arange(B * M, dtype=np.int64).reshape(B, M, 1) * n_bins + r_bin * cfg.n_theta + t_bin)
    counts = np.bincount(flat[valid], minlength=B * M * n_bins).astype(np.float32)
    counts = counts.reshape(B, M, n_bins)
    return counts[0] if single else counts


def _mean_distance(dist: np.ndarray) -> np.ndarray:
    """Per-frame mean pairwise distance of ``(B, M, M)`` float32 distances, as float32.

    Accumulated in float64: for pixel key points every partial sum is exactly representable
    (float32 lengths above 1 are multiples of 2**-23 and the sums stay below 2**30), so the
    mean does not depend on the summation order and every implementation gets the same one.
    The zero diagonal is excluded by the count; a degenerate frame (all points equal) gets 1.
    """
    M = dist.shape[-1]
    mean = (dist.sum(axis=(-2, -1), dtype=np.float64) / (M * (M - 1))).astype(np.float32)
    return np.where(mean > 0, mean, np.float32(1.0))


def _angle_bins(dx: np.ndarray, dy: np.ndarray, n_theta: int) -> np.ndarray:
    """Angular bin of float32 difference vectors: ``floor((atan2 + pi) n_theta / 2 pi)``."""
    theta = np.arctan2(dy, dx)
    t_bin = np.floor((theta + np.pi) * (n_theta / (2 * np.pi))).astype(np.int64)
    np.clip(t_bin, 0, n_theta - 1, out=t_bin)
    return t_bin


def ring_thresholds(mean: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Per-frame float32 distance thresholds equivalent to the reference's radial binning.

    For each frame mean ``m`` and ring edge ``e`` (float32), the smallest float32 ``t`` with
    ``fl(t / m) >= e``. Correctly rounded division by a positive number is monotone, so for
    every float32 distance ``d``: ``fl(d / m) >= e`` iff ``d >= t``. The radial bin is then
    the number of thresholds ``<= d``, bit-identical to ``searchsorted(edges, d / m)``.

    mean : (B,) float32, positive. Returns (B, n_r) float32.
    """
    edges = radial_edges(cfg).astype(np.float32)
    m = np.asarray(mean, dtype=np.float32)[:, None]
    t = (edges.astype(np.float64) * m).astype(np.float32)     # within an ulp or two
    zero, inf = np.float32(0.0), np.float32(np.inf)
    for _ in range(64):
        low = (t / m) < edges                                  # t itself does not qualify
        below = np.nextafter(t, zero)
        high = ((below / m) >= edges) & (below < t)            # a smaller float32 does
        if not (low.any() or high.any()):
            return t
        t = np.where(low, np.nextafter(t, inf), np.where(high, below, t))
    raise AssertionError("ring thresholds did not converge")  # unreachable: starts within ulps


@dataclass(frozen=True)
class _Tables:
    """Lookup tables over the integer difference vectors ``|dx|, |dy| < half``.

    Index of ``(dx, dy)``: ``(dy + half - 1) * stride + (dx + half - 1)``, so that for pixel
    codes ``c = y * stride + x`` the index of ``p_j - p_i`` is ``c_j - c_i + off``, and the
    index of ``-(dx, dy)`` is ``2 * off - index`` (the tables read backwards).
    """

    half: int
    stride: int
    off: int
    dist: np.ndarray        # float32 sqrt(dx*dx + dy*dy), exactly the reference's
    theta_bin: np.ndarray   # uint8 angular bin, by the reference's arithmetic
    theta_bin_rev: np.ndarray  # theta_bin[::-1]: the bin of the opposite vector


@functools.lru_cache(maxsize=4)
def _tables(half: int, n_theta: int) -> _Tables:
    stride = 2 * half - 1
    r = np.arange(-(half - 1), half, dtype=np.float32)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    dist = np.sqrt(dx * dx + dy * dy).ravel()
    theta_bin = _angle_bins(dx, dy, n_theta).astype(np.uint8).ravel()
    for a in (dist, theta_bin):
        a.flags.writeable = False
    rev = np.ascontiguousarray(theta_bin[::-1])
    rev.flags.writeable = False
    return _Tables(half, stride, (half - 1) * stride + (half - 1), dist, theta_bin, rev)


def _table_half(extent: int) -> int | None:
    """Smallest power-of-two table size (>= 64) covering coordinates ``0 .. extent - 1``."""
    half = 64
    while half < extent:
        half *= 2
    return half if half <= _MAX_HALF else None


def _grid_half(points: np.ndarray) -> int | None:
    """The table size for float32 points all on the pixel grid inside the tables, else None
    (the reference then handles them)."""
    if points.size == 0 or not np.isfinite(points).all():
        return None
    if points.min() < 0 or not np.array_equal(points, np.round(points)):
        return None
    return _table_half(int(points.max()) + 1)


def _sc_counts(codes: np.ndarray, tab: _Tables, cfg: FeatureConfig,
               divisor: float = 1.0) -> np.ndarray:
    """Shape contexts of ``(B, M)`` pixel codes: ``counts / divisor`` (float32), bit-identical
    to ``shape_contexts`` on the same points (divided by float32 ``divisor``)."""
    kernels = accel.kernels()
    B, M = codes.shape
    if kernels is not None:
        out = np.empty((B, M, cfg.n_bins), dtype=np.float32)
        kernels.shape_contexts(codes, tab.dist, tab.theta_bin, tab.theta_bin_rev, tab.off,
                         radial_edges(cfg).astype(np.float32), cfg.n_theta, np.float32(divisor),
                         out)
        return out
    out = np.empty((B, M, cfg.n_bins), dtype=np.float32)
    for s in range(0, B, _CHUNK):
        out[s:s + _CHUNK] = _sc_counts_numpy(codes[s:s + _CHUNK], tab, cfg)
    if divisor != 1.0:
        out /= np.float32(divisor)
    return out


def _sc_counts_numpy(codes: np.ndarray, tab: _Tables, cfg: FeatureConfig) -> np.ndarray:
    B, M = codes.shape
    n_r, n_t, n_bins = cfg.n_r, cfg.n_theta, cfg.n_bins
    idx = np.subtract((codes + tab.off)[:, None, :], codes[:, :, None])   # table index of p_j - p_i
    dist = tab.dist.take(idx, mode="clip")                               # in range by construction
    thr = ring_thresholds(_mean_distance(dist), cfg)
    # Radial bin = number of ring thresholds <= d (n_r = outside the outer ring).
    key_t = np.uint8 if n_bins + n_t <= 256 else np.uint16
    key = np.greater_equal(dist, thr[:, 0, None, None]).astype(key_t)
    hit = np.empty(dist.shape, dtype=np.bool_)
    for r in range(1, n_r):
        np.greater_equal(dist, thr[:, r, None, None], out=hit)
        key += hit
    key *= key_t(n_t)
    key += tab.theta_bin.take(idx, mode="clip")
    # One bincount over (row, bin); the n_theta bins past n_bins collect the dropped pairs.
    width = n_bins + n_t
    flat = key.astype(np.intp)
    flat += (np.arange(B * M, dtype=np.intp) * width).reshape(B, M, 1)
    counts = np.bincount(flat.ravel(), minlength=B * M * width).reshape(B, M, width)[:, :, :n_bins]
    counts[:, :, tab.theta_bin[tab.off]] -= 1     # the diagonal: distance 0, bin (0, theta(0, 0))
    return counts.astype(np.float32)


def shape_contexts_fast(points: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """``shape_contexts`` with the same signature and bit-identical output.

    Key points on the pixel grid (integer coordinates in ``[0, 1024)``, as frames give) take
    the table-driven path; anything else goes to the reference.
    """
    pts = np.asarray(points, dtype=np.float32)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    half = _grid_half(pts)
    if half is None:
        return shape_contexts(points, cfg)
    tab = _tables(half, cfg.n_theta)
    xy = pts.astype(np.intp)
    codes = xy[..., 1] * tab.stride + xy[..., 0]
    out = _sc_counts(codes, tab, cfg)
    return out[0] if single else out


def frame_key_points(frame: np.ndarray, cfg: FeatureConfig,
                     rng: np.random.Generator) -> np.ndarray | None:
    """Key points ``(M, 2)`` of one frame, or None when it has too few edge points (missing)."""
    pts = edge_points(edge_map(frame, cfg))
    if len(pts) < max(cfg.min_edge_points, 2):
        return None
    return key_points(pts, cfg.n_keypoints, rng)


def frame_features(frames: np.ndarray, cfg: FeatureConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Shape contexts of a batch of frames.

    Parameters
    ----------
    frames : ndarray of shape (B, H, W), uint8

    Returns
    -------
    descriptors : ndarray of shape (B, M, n_bins), float32
        Shape-context counts divided by ``M - 1`` (so they do not depend on M); zeros for
        missing frames.
    missing : ndarray of shape (B,), bool
        Frames with fewer than ``min_edge_points`` edge pixels.

    Bit-identical to ``frame_features_reference`` (and draws the same random numbers): the
    same edges and key points, kept as flat pixel indices, and ``shape_contexts_fast``.
    """
    frames = np.asarray(frames)
    B = len(frames)
    M = cfg.n_keypoints
    if frames.ndim != 3 or B == 0:
        return frame_features_reference(frames, cfg, rng)
    H, W = frames.shape[1:]
    half = _table_half(max(H, W))
    if half is None:
        return frame_features_reference(frames, cfg, rng)
    tab = _tables(half, cfg.n_theta)
    codes = np.empty((B, M), dtype=np.intp)
    missing = np.zeros(B, dtype=bool)
    min_points = max(cfg.min_edge_points, 2)
    steps = np.arange(M, dtype=np.int64)
    for b in range(B):
        flat = frame_edge_indices(frames[b], cfg)
        n = len(flat)
        if n < min_points:
            missing[b] = True
            codes[b] = 0
            continue
        start = int(rng.integers(n))
        sel = flat[(start + (steps * n) // M) % n]      # key_point_indices, inlined
        y, x = np.divmod(sel, W)
        codes[b] = y * tab.stride + x
    desc = np.zeros((B, M, cfg.n_bins), dtype=np.float32)
    ok = ~missing
    if ok.all():
        desc = _sc_counts(codes, tab, cfg, divisor=M - 1)
    elif ok.any():
        desc[ok] = _sc_counts(codes[ok], tab, cfg, divisor=M - 1)
    return desc, missing


def frame_features_reference(frames: np.ndarray, cfg: FeatureConfig,
                             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The plain version of ``frame_features``: key points per frame, ``shape_contexts``."""
    frames = np.asarray(frames)
    B = len(frames)
    M = cfg.n_keypoints
    kp = np.zeros((B, M, 2), dtype=np.float32)
    missing = np.zeros(B, dtype=bool)
    for b in range(B):
        pts = frame_key_points(frames[b], cfg, rng)
        if pts is None:
            missing[b] = True
        else:
            kp[b] = pts
    desc = np.zeros((B, M, cfg.n_bins), dtype=np.float32)
    ok = ~missing
    if ok.any():
        desc[ok] = shape_contexts(kp[ok], cfg) / np.float32(M - 1)
    return desc, missing
