"""Compiled kernels (numba) for the hot paths; imported only through ``flexstate.accel``.

Each kernel does what its numpy version does, in one pass and without temporaries:

- ``shape_contexts``: the table-driven shape contexts of ``features._sc_counts_numpy``, over
  the pairs ``i < j`` only (a pair's length is shared, its opposite angle comes from the
  reversed table). Bit-identical to ``features.shape_contexts``: the same float32 lengths,
  the same float64 mean, the same float32 ``dist / mean`` compared against the ring edges.
- ``canny_indices``: the rest of Canny without hysteresis (L2 gradient) after OpenCV's own
  Sobel derivatives, and the raster-order list of edge pixels, in one pass. Bit-identical to
  ``np.flatnonzero(cv2.Canny(img, t, t, L2gradient=True))``: with both thresholds equal,
  Canny keeps exactly the non-maximum-suppressed pixels whose squared gradient exceeds
  ``floor(t * t)`` (the weak ones it would trace all touch a strong one).
- ``filter_step``: one step of the scaled forward recursion of ``hmm.ForwardFilter`` with
  its read-out; against the numpy backend it agrees to rounding (about 1e-15 relative).

All kernels release the GIL (``nogil``), so a feature thread and a filter thread overlap.
Compiled on first use and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit

__all__ = ["numba_version", "canny_indices", "shape_contexts", "filter_step", "warm_up"]

numba_version = numba.__version__


@njit(nogil=True, cache=True)
def canny_indices(dx, dy, low, mag, out):  # pragma: no cover - compiled
    """dx, dy (H, W) int16: the 3x3 Sobel derivatives (BORDER_REPLICATE), as cv2.Canny
    computes them; low = floor(t*t); mag (H+2, W+2) int32 scratch whose border is zero.
    Writes the flat indices y*W+x of the pixels that ``cv2.Canny(img, t, t, L2gradient=True)``
    marks, in raster order, to out (H*W,) and returns how many there are."""
    H, W = dx.shape
    # Squared magnitudes, zero outside the image (as OpenCV's ring buffer of rows).
    for y in range(H):
        gxr = dx[y]
        gyr = dy[y]
        mr = mag[y + 1]
        for x in range(W):
            gx = np.int32(gxr[x])
            gy = np.int32(gyr[x])
            mr[x + 1] = gx * gx + gy * gy
    # Non-maximum suppression with OpenCV's sectors and tie rules (CANNY_SHIFT 15,
    # TG22 = round(tan(22.5 deg) * 2**15)); only the few pixels above the threshold get here.
    tg22 = 13573
    n = 0
    for y in range(H):
        above = mag[y]
        row = mag[y + 1]
        below = mag[y + 2]
        for x in range(W):
            m = row[x + 1]
            if m <= low:
                continue
            xs = np.int64(dx[y, x])
            ys = np.int64(dy[y, x])
            ax = xs if xs >= 0 else -xs
            ay = (ys if ys >= 0 else -ys) << 15
            tg22x = ax * tg22
            if ay < tg22x:
                keep = m > row[x] and m >= row[x + 2]
            else:
                tg67x = tg22x + (ax << 16)
                if ay > tg67x:
                    keep = m > above[x + 1] and m >= below[x + 1]
                else:
                    s = -1 if (xs ^ ys) < 0 else 1
                    keep = m > above[x + 1 - s] and m > below[x + 1 + s]
            if keep:
                out[n] = y * W + x
                n += 1
    return n


@njit(nogil=True, cache=True)
def _ring_thresholds(mean, edges, thr):  # pragma: no cover - compiled
    """features.ring_thresholds for one frame: the smallest float32 t with fl(t / mean) >= e,
    so that fl(d / mean) >= e iff d >= t (division by a positive number is monotone)."""
    zero = np.float32(0.0)
    inf = np.float32(np.inf)
    for k in range(edges.shape[0]):
        e = edges[k]
        t = np.float32(np.float64(e) * np.float64(mean))
        while t / mean < e:
            t = np.nextafter(t, inf)
        while True:
            below = np.nextafter(t, zero)
            if below < t and below / mean >= e:
                t = below
            else:
                break
        thr[k] = t


@njit(nogil=True, cache=True)
def shape_contexts(codes, dist_table, theta_bin, theta_bin_rev, off, edges, n_theta, divisor,
                   out):  # pragma: no cover - compiled
    """codes (B, M) int64 pixel codes; out (B, M, n_r * n_theta) float32 = counts / divisor."""
    B, M = codes.shape
    n_r = edges.shape[0]
    n_bins = n_r * n_theta
    hist = np.zeros((M, n_bins), np.int32)
    thr = np.empty(n_r, np.float32)
    n_pairs = M * (M - 1)
    for b in range(B):
        c = codes[b]
        # Four partial sums: the float64 sum of pixel-grid lengths is exact in any order.
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for i in range(M):
            base = off - c[i]
            j = i + 1
            while j + 3 < M:
                s0 += dist_table[c[j] + base]
                s1 += dist_table[c[j + 1] + base]
                s2 += dist_table[c[j + 2] + base]
                s3 += dist_table[c[j + 3] + base]
                j += 4
            while j < M:
                s0 += dist_table[c[j] + base]
                j += 1
        # Both triangles: 2 * total.
        mean = np.float32(2.0 * ((s0 + s1) + (s2 + s3)) / n_pairs)
        if not mean > 0:
            mean = np.float32(1.0)
        _ring_thresholds(mean, edges, thr)
        t_out = thr[n_r - 1]
        for i in range(M):
            base = off - c[i]
            for j in range(i + 1, M):
                idx = c[j] + base
                d = dist_table[idx]
                if d >= t_out:
                    continue
                rb = 0
                for k in range(n_r - 1):
                    rb += d >= thr[k]
                hist[i, rb * n_theta + theta_bin[idx]] += 1
                hist[j, rb * n_theta + theta_bin_rev[idx]] += 1
        for i in range(M):
            for k in range(n_bins):
                out[b, i, k] = np.float32(hist[i, k]) / divisor
                hist[i, k] = 0


@njit(nogil=True, cache=True, inline="always")
def _advance(alpha, pred, transmat, loglik, le, has_emission, first):  # pragma: no cover
    """One scaled forward step for every action, in place (see hmm.ForwardFilter)."""
    A, R = alpha.shape
    if not first:
        for a in range(A):
            for j in range(R):
                pred[j] = 0.0
            for i in range(R):
                ai = alpha[a, i]
                if ai != 0.0:
                    for j in range(R):
                        pred[j] += ai * transmat[a, i, j]
            for j in range(R):
                alpha[a, j] = pred[j]
    if not has_emission:
        return
    m = le[0]
    for j in range(1, R):
        if le[j] > m or np.isnan(le[j]):
            m = le[j]
    if not np.isfinite(m):
        for a in range(A):
            loglik[a] = -np.inf
            for j in range(R):
                alpha[a, j] = 0.0
        return
    for j in range(R):
        pred[j] = np.exp(le[j] - m)
    for a in range(A):
        c = 0.0
        for j in range(R):
            alpha[a, j] *= pred[j]
            c += alpha[a, j]
        if c > 0.0:
            loglik[a] += np.log(c) + m
            for j in range(R):
                alpha[a, j] /= c
        else:                       # a zero-probability path: this action is out, for good
            loglik[a] = -np.inf
            for j in range(R):
                alpha[a, j] = 0.0


@njit(nogil=True, cache=True)
def filter_step(alpha, pred, transmat, loglik, le, has_emission, first, post,
                state_post):  # pragma: no cover - compiled
    """``_advance`` then the read-out into ``post`` (A,) and ``state_post`` (R,); returns
    the MAP state."""
    _advance(alpha, pred, transmat, loglik, le, has_emission, first)
    A, R = alpha.shape
    mx = loglik[0]
    for a in range(1, A):
        if loglik[a] > mx:
            mx = loglik[a]
    if np.isfinite(mx):
        s = 0.0
        for a in range(A):
            post[a] = np.exp(loglik[a] - mx)
            s += post[a]
        for a in range(A):
            post[a] /= s
    else:
        for a in range(A):
            post[a] = 1.0 / A
    total = 0.0
    for j in range(R):
        v = 0.0
        for a in range(A):
            v += post[a] * alpha[a, j]
        state_post[j] = v
        total += v
    best = 0
    if total > 0.0:
        for j in range(R):
            state_post[j] /= total
            if state_post[j] > state_post[best]:
                best = j
    else:
        for j in range(R):
            state_post[j] = 1.0 / R
    return best


def warm_up() -> None:
    """Compile (or load from the cache) every kernel with the types the library uses.

    Called with small arrays of exactly the dtypes ``flexstate.methods.paper.features`` passes, so this
    module imports nothing of flexstate's (it is a leaf: no import circle through accel)."""
    half = 3
    stride = 2 * half - 1
    table = np.ones(stride * stride, np.float32)
    bins = np.zeros(stride * stride, np.uint8)
    shape_contexts(np.array([[0, 1, stride, stride + 1]], np.int64), table, bins, bins.copy(),
                   (half - 1) * stride + (half - 1), np.array([0.5, 1.0, 2.0], np.float32), 2,
                   np.float32(1.0), np.empty((1, 4, 6), np.float32))
    d = np.zeros((8, 8), np.int16)
    canny_indices(d, d, 100, np.zeros((10, 10), np.int32), np.empty(64, np.int64))
    A, R = 2, 3
    alpha = np.full((A, R), 1.0 / R)
    pred = np.empty(R)
    T = np.full((A, R, R), 1.0 / R)
    ll = np.zeros(A)
    filter_step(alpha, pred, T, ll, np.zeros(R), True, True, np.empty(A), np.empty(R))
