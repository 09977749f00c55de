"""The obvious per-frame implementation of the feature path, as a benchmark alternative.

One frame at a time, straight from the definitions: Canny edges, the raster-ordered edge
pixels, M key points, a full pairwise distance matrix, ``arctan2`` and ``searchsorted`` for
the log-polar bins, brute-force nearest shapemes, PCA and the Gaussian densities with
``einsum``. It consumes the random generator exactly like flexstate (one draw per frame with
enough edges), so both give the same numbers for the same seed, which the benchmark checks.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["plain_frame_log_emission"]

_LOG_2PI = float(np.log(2 * np.pi))


def _shape_context(pts: np.ndarray, n_r: int, n_theta: int, r_inner: float,
                   r_outer: float) -> np.ndarray:
    M = len(pts)
    d = pts[None, :, :] - pts[:, None, :]
    dist = np.sqrt((d * d).sum(-1))
    mean = dist.sum() / (M * (M - 1))
    mean = mean if mean > 0 else np.float32(1.0)
    r = dist / mean
    edges = np.logspace(np.log10(r_inner), np.log10(r_outer), n_r).astype(np.float32)
    r_bin = np.searchsorted(edges, r, side="right")
    t_bin = np.floor((np.arctan2(d[..., 1], d[..., 0]) + np.pi) * (n_theta / (2 * np.pi)))
    t_bin = np.clip(t_bin.astype(np.int64), 0, n_theta - 1)
    ok = (r_bin < n_r) & ~np.eye(M, dtype=bool)
    rows = np.broadcast_to(np.arange(M)[:, None], (M, M))
    flat = rows[ok] * (n_r * n_theta) + r_bin[ok] * n_theta + t_bin[ok]
    return np.bincount(flat, minlength=M * n_r * n_theta).reshape(M, -1).astype(np.float32)


def plain_frame_log_emission(frame: np.ndarray, model, rng: np.random.Generator
                             ) -> np.ndarray | None:
    """log pi_i N(x | mu_i, Sigma_i) (R,) of one (H, W) uint8 frame, None when missing."""
    fc = model.config.features
    img = cv2.GaussianBlur(frame, (fc.blur_ksize, fc.blur_ksize), 0) if fc.blur_ksize else frame
    low = fc.canny_low if fc.hysteresis else fc.canny_high
    edges = cv2.Canny(img, low, fc.canny_high, L2gradient=True)
    ys, xs = np.nonzero(edges)
    if len(xs) < max(fc.min_edge_points, 2):
        return None
    pts = np.stack([xs, ys], 1).astype(np.float32)
    M = fc.n_keypoints
    start = int(rng.integers(len(pts)))
    kp = pts[(start + (np.arange(M) * len(pts)) // M) % len(pts)]
    desc = _shape_context(kp, fc.n_r, fc.n_theta, fc.r_inner, fc.r_outer) / np.float32(M - 1)
    c = model.shapemes
    nearest = ((desc[:, None, :] - c[None, :, :]) ** 2).sum(-1).argmin(1)
    sh = np.bincount(nearest, minlength=len(c)) / float(M)
    ss = model.state_space
    x = (sh - ss.pca_mean_) @ ss.pca_components_.T
    Q = len(x)
    out = np.empty(ss.n_states)
    for i in range(ss.n_states):
        L = np.linalg.cholesky(ss.covariances_[i])
        z = np.linalg.solve(L, x - ss.means_[i])
        out[i] = -0.5 * (Q * _LOG_2PI + z @ z) - np.log(np.diag(L)).sum()
    if model.config.emission_weights:
        with np.errstate(divide="ignore"):
            out += np.log(ss.weights_)
    return out
