"""Per-frame features (METHOD.md steps 1-3): edges -> key points -> shape contexts.

Everything after the edge detector is batched over frames: ``shape_contexts`` takes a
``(B, M, 2)`` block of key points and bins all ``B*M*M`` pairs in one pass.
"""

from __future__ import annotations

import cv2
import numpy as np

from flexstate.config import FeatureConfig

__all__ = [
    "edge_map",
    "edge_points",
    "key_point_indices",
    "key_points",
    "radial_edges",
    "shape_contexts",
    "frame_key_points",
    "frame_features",
]


def edge_map(frame: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Canny edges of one ``(H, W)`` uint8 frame, as a uint8 mask (255 = edge).

    Without hysteresis (the paper's choice) both thresholds equal ``canny_high``: a pixel is
    an edge iff its non-maximum-suppressed gradient exceeds it, with no weak-edge tracing.
    """
    img = frame
    if cfg.blur_ksize:
        img = cv2.GaussianBlur(frame, (cfg.blur_ksize, cfg.blur_ksize), 0)
    low = cfg.canny_low if cfg.hysteresis else cfg.canny_high
    return cv2.Canny(img, low, cfg.canny_high, L2gradient=True)


def edge_points(edges: np.ndarray) -> np.ndarray:
    """Edge pixels as ``(n, 2)`` float32 ``(x, y)`` in raster order (the paper's ordered list)."""
    ys, xs = np.nonzero(edges)
    return np.stack([xs, ys], axis=1).astype(np.float32)


def key_point_indices(n_points: int, n_keypoints: int, start: int) -> np.ndarray:
    """Paper Alg. 2: a first index ``start``, then ``M-1`` more evenly spaced through the list."""
    return (start + (np.arange(n_keypoints, dtype=np.int64) * n_points) // n_keypoints) % n_points


def key_points(points: np.ndarray, n_keypoints: int, rng: np.random.Generator) -> np.ndarray:
    """``M`` key points of an ``(n, 2)`` point list from a random start; ``(M, 2)``."""
    start = int(rng.integers(len(points)))
    return points[key_point_indices(len(points), n_keypoints, start)]


def radial_edges(cfg: FeatureConfig) -> np.ndarray:
    """The ``n_r`` log-spaced ring radii (normalised units): bin 0 is ``[0, r_inner)``,
    bin k is ``[edges[k-1], edges[k])``, and ``r >= r_outer`` falls outside."""
    return np.logspace(np.log10(cfg.r_inner), np.log10(cfg.r_outer), cfg.n_r)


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
    """
    pts = np.asarray(points, dtype=np.float32)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    B, M, _ = pts.shape
    d = pts[:, None, :, :] - pts[:, :, None, :]            # d[b, i, j] = p_j - p_i
    dx, dy = d[..., 0], d[..., 1]
    dist = np.sqrt(dx * dx + dy * dy)
    mean = dist.sum(axis=(1, 2)) / (M * (M - 1))            # diagonal is 0: excluded by the count
    mean = np.where(mean > 0, mean, 1.0).astype(np.float32)
    r = dist / mean[:, None, None]
    r_bin = np.searchsorted(radial_edges(cfg).astype(np.float32), r, side="right")
    theta = np.arctan2(dy, dx)
    t_bin = np.floor((theta + np.pi) * (cfg.n_theta / (2 * np.pi))).astype(np.int64)
    np.clip(t_bin, 0, cfg.n_theta - 1, out=t_bin)
    valid = r_bin < cfg.n_r
    valid &= ~np.eye(M, dtype=bool)[None]
    n_bins = cfg.n_bins
    flat = (np.arange(B * M, dtype=np.int64).reshape(B, M, 1) * n_bins + r_bin * cfg.n_theta + t_bin)
    counts = np.bincount(flat[valid], minlength=B * M * n_bins).astype(np.float32)
    counts = counts.reshape(B, M, n_bins)
    return counts[0] if single else counts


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
    """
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
