"""The folded result against the flat object: a still-scene reader that needs no arms in view.

The fold events (``flexstate.methods.events.events``) find a still scene's folds by the arms that cross the
image border between them; a scene in which the cloth folds with no arm in view (another
generator, a robot out of frame) gives them nothing to read. This reader takes the object's
own outline instead, at the episode's pace:

1. **The object.** Every frame at 64 x 64, blurred; the object is the minority side of an Otsu
   threshold of the first frames (brighter or darker than the table, whichever it is), with
   the lamp's flicker divided out by a gain fitted on the table around it.
2. **The flat object's frame.** The first frames' mask gives the centre, the scale (square
   root of the area) and the upright angle (within +-36 deg, the mirror axis of best
   left-right symmetry): every later mask is read in that frame, so the numbers do not
   depend on where the object lies, how it is turned or how close the camera is.
3. **The folds.** Runs of frames whose mask area stays within 1 % of the flat area (plateaus);
   two consecutive plateaus whose areas differ by more than 5 % have a fold between them,
   and the part that vanished says which fold it was (left, right or top of the flat object).
4. **The numbers** (``NAMES``): the final mask's size, extent, place, mirror asymmetry,
   solidity, rectangularity and edge angle in the flat object's frame; its area against the
   flat area; how many folds, whether the last was the top fold and where the last fold's
   vanished part lay; how much of the final mask is shaded unlike its bulk (a flap left
   standing); the final mask's own aspect, rectangularity, solidity and corner count; and
   when the last fold came (a fraction of the episode).

The classifier is one diagonal Gaussian per action on the standardised numbers (naive Bayes
with a variance floor, as scikit-learn's ``GaussianNB(var_smoothing=...)``): a good fold is
alike every time and a bad one is bad in its own way, which a per-action spread models and a
shared boundary does not. Its decision's probability is the leave-one-out precision of the
answered action, as for the fold events, and an episode far from every training episode
ends ``unknown`` (``NOVELTY_K``). Measured in docs/results.md ("The folded shape").
"""

from __future__ import annotations

import cv2
import numpy as np

from flexstate.methods.events.events import EventReadout

__all__ = ["N_SHAPE", "NAMES", "shape_features", "ShapeReadout", "object_masks", "plateaus"]

NAMES = ("area", "width", "height", "dx", "dy", "asymmetry", "solidity", "rect_fill", "edge_angle",
         "area_ratio", "folds", "top_last", "last_dy", "last_dx", "shaded", "grey_spread",
         "own_aspect", "own_rect_fill", "own_solidity", "own_corners", "own_parts", "last_fold_at")
N_SHAPE = len(NAMES)
N = 64                      # side of the flat object's frame
PLATEAU_WIN = 9             # frames of a plateau's window
PLATEAU_TOL = 0.01          # its area stays within this share of the flat area
PLATEAU_MIN = 8             # frames of a plateau
FOLD_DROP = 0.05            # a fold changes the area by this share of the flat area
ANGLES = np.arange(-36.0, 36.1, 2.0)   # upright angles tried (the object lies within +-36 deg)
VAR_FLOOR = 1e-2            # variance floor of the standardised numbers (GaussianNB's var_smoothing)
MIN_FRAMES = 10


def object_masks(small: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """(T, 64, 64) uint8 -> (masks (T, 64, 64) bool, gain-corrected blurred frames, the
    threshold, whether the object is brighter than the table)."""
    x = np.stack([cv2.GaussianBlur(f.astype(np.float32), (5, 5), 1.0) for f in small])
    ref = np.median(x[:5], 0)
    thr = float(cv2.threshold(np.clip(ref, 0, 255).astype(np.uint8), 0, 255,
                              cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0])
    above = ref > thr
    bright = bool(above.mean() <= 0.5)     # the object is the smaller side
    table = ~above if bright else above
    if table.sum() < 10:
        table = np.ones_like(table)
    # The lamp's flicker: a gain fitted on the table as it was at the start.
    g = np.median(x[:, table] / (ref[table] + 1e-3), axis=1)
    x = x / np.maximum(g, 1e-3)[:, None, None]
    return (x > thr) if bright else (x < thr), x, thr, bright


def _upright(mask0: np.ndarray) -> tuple[float, float, float, float]:
    """Centre (x, y), the angle that makes the flat object most left-right symmetric, scale."""
    ys, xs = np.nonzero(mask0)
    cx, cy = float(xs.mean()), float(ys.mean())
    m = mask0.astype(np.uint8)
    mirror = np.array([[-1, 0, 2 * cx], [0, 1, 0]], np.float32)
    best, angle = -1.0, 0.0
    for a in ANGLES:
        r = cv2.warpAffine(m, cv2.getRotationMatrix2D((cx, cy), float(a), 1.0), m.shape[::-1],
                           flags=cv2.INTER_NEAREST)
        f = cv2.warpAffine(r, mirror, m.shape[::-1], flags=cv2.INTER_NEAREST)
        iou = float((r & f).sum()) / max(float((r | f).sum()), 1.0)
        if iou > best:
            best, angle = iou, float(a)
    return cx, cy, angle, float(np.sqrt(mask0.sum()))


def _in_frame(mask: np.ndarray, cx: float, cy: float, angle: float, scale: float) -> np.ndarray:
    """A mask in the flat object's frame: upright, centred, the flat area about (N/2)^2."""
    M = cv2.getRotationMatrix2D((cx, cy), angle, (N / 2) / scale)
    M[0, 2] += N / 2 - cx
    M[1, 2] += N / 2 - cy
    return cv2.warpAffine(mask.astype(np.uint8), M, (N, N), flags=cv2.INTER_NEAREST).astype(bool)


def _outline(m: np.ndarray) -> np.ndarray:
    """Area, width, height, dx, dy, mirror asymmetry, solidity, rectangle fill, edge angle of a
    mask in the flat object's frame."""
    ys, xs = np.nonzero(m)
    cnts, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    c = max(cnts, key=cv2.contourArea)
    f = m[:, ::-1]
    asym = 1.0 - float((m & f).sum()) / max(float((m | f).sum()), 1.0)
    solidity = float(m.sum()) / max(cv2.contourArea(cv2.convexHull(c)), 1.0)
    (_, _), (rw, rh), ang = cv2.minAreaRect(c)
    ang = ang % 90.0
    return np.array([m.mean(), (xs.max() - xs.min() + 1) / N, (ys.max() - ys.min() + 1) / N,
                     xs.mean() / N - 0.5, ys.mean() / N - 0.5, asym, solidity,
                     float(m.sum()) / max(rw * rh, 1.0), min(ang, 90.0 - ang)])


def _own(m: np.ndarray) -> np.ndarray:
    """Aspect, rectangle fill, solidity, corners and parts of a mask in its own frame."""
    cnts, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    c = max(cnts, key=cv2.contourArea)
    (_, _), (rw, rh), _ = cv2.minAreaRect(c)
    area = max(cv2.contourArea(c), 1.0)
    corners = len(cv2.approxPolyDP(c, 0.04 * cv2.arcLength(c, True), True))
    return np.array([max(rw, rh) / max(min(rw, rh), 1.0), area / max(rw * rh, 1.0),
                     area / max(cv2.contourArea(cv2.convexHull(c)), 1.0), float(corners), float(len(cnts))])


def plateaus(area: np.ndarray, flat: float) -> list[tuple[int, int]]:
    """Runs ``(first, end)`` of at least PLATEAU_MIN frames whose area stays within
    PLATEAU_TOL x ``flat``; neighbouring runs of the same area are one."""
    T = len(area)
    ok = np.zeros(T, bool)
    if T >= PLATEAU_WIN:
        w = np.lib.stride_tricks.sliding_window_view(area, PLATEAU_WIN)
        for t in np.nonzero(w.max(1) - w.min(1) < PLATEAU_TOL * flat)[0]:
            ok[t:t + PLATEAU_WIN] = True
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    runs = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= PLATEAU_MIN]
    merged: list[tuple[int, int]] = []
    for r in runs:
        if merged and abs(np.median(area[r[0]:r[1]]) - np.median(area[merged[-1][0]:merged[-1][1]])) \
                < 3 * PLATEAU_TOL * flat:
            merged[-1] = (merged[-1][0], r[1])
        else:
            merged.append(r)
    return merged


def shape_features(small: np.ndarray) -> np.ndarray:
    """The N_SHAPE numbers (``NAMES``) of one episode's frames at 64 x 64 (uint8); zeros where
    there is no object to read (too few frames, an empty or whole-frame mask)."""
    small = np.asarray(small)
    if len(small) < MIN_FRAMES:
        return np.zeros(N_SHAPE)
    masks, x, thr, _ = object_masks(small)
    m0 = np.median(masks[:5].astype(np.uint8), 0).astype(bool)
    mT = np.median(masks[-10:].astype(np.uint8), 0).astype(bool)
    if m0.sum() < 10 or mT.sum() < 5 or m0.mean() > 0.9:
        return np.zeros(N_SHAPE)
    cx, cy, angle, scale = _upright(m0)
    F0, FT = _in_frame(m0, cx, cy, angle, scale), _in_frame(mT, cx, cy, angle, scale)
    if FT.sum() < 3 or F0.sum() < 3:
        return np.zeros(N_SHAPE)
    area = masks.mean((1, 2))
    flat = float(area[:5].mean())
    runs = plateaus(area, flat)
    P = [np.median(masks[t:u].astype(np.uint8), 0).astype(bool) for t, u in runs]
    folds = []          # (dx, dy of the vanished part, start of the plateau after it / T)
    for k in range(1, len(P)):
        if abs(P[k - 1].mean() - P[k].mean()) > FOLD_DROP * flat:
            gone = _in_frame(P[k - 1], cx, cy, angle, scale) & ~_in_frame(P[k], cx, cy, angle, scale)
            if gone.any():
                ys, xs = np.nonzero(gone)
                folds.append((xs.mean() / N - 0.5, ys.mean() / N - 0.5, runs[k][0] / len(small)))
    if folds:
        tops = [i for i, (dx, dy, _) in enumerate(folds) if dy < 0 and abs(dx) < abs(dy)]
        top_last = float(bool(tops) and tops[-1] == len(folds) - 1)
        last_dx, last_dy, last_at = abs(folds[-1][0]), folds[-1][1], folds[-1][2]
    else:
        top_last, last_dx, last_dy, last_at = 0.0, 0.0, 0.0, 1.0
    grey = x[-10:].mean(0)[mT]
    bulk = float(np.median(grey))
    shaded = float(np.mean(np.abs(grey - bulk) > 12.0))
    spread = float(grey.std() / (abs(bulk - thr) + 1.0))
    outline = _outline(FT)
    return np.concatenate([outline, [outline[0] / max(float(F0.mean()), 1e-6), float(len(folds)), top_last,
                                     last_dy, last_dx, shaded, spread], _own(mT), [last_at]])


class ShapeReadout(EventReadout):
    """One diagonal Gaussian per action on standardised shape numbers. Everything but the
    classifier is the fold events' ``EventReadout`` (standardising, the leave-one-out
    estimate, the precision, novelty, the arrays under ``shape.``).

    >>> X = np.array([[1.0, 0.0], [1.1, 0.1], [0.9, -0.1], [1.0, 0.05],     # good: alike
    ...               [2.0, 1.0], [0.0, -1.5], [1.5, 2.0], [-0.5, 1.0]])    # bad: each its own way
    >>> r = ShapeReadout().fit(X, np.array([0, 0, 0, 0, 1, 1, 1, 1]), 2)
    >>> int(np.argmax(r.predict_proba(np.array([1.0, 0.0])))), int(np.argmax(r.predict_proba(np.array([1.0, 1.5]))))
    (0, 1)
    """

    PREFIX, N_NUMBERS, MIN_KEPT = "shape", N_SHAPE, 2

    def _proba(self, z: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        X, y = (self.X_, self.y_) if keep is None else (self.X_[keep], self.y_[keep])
        floor = VAR_FLOOR * max(float(X.var(0).max()), 1e-9)
        logp = np.full(self.n_actions, -np.inf)
        for c in range(self.n_actions):
            Xc = X[y == c]
            if not len(Xc):
                continue
            mu, var = Xc.mean(0), Xc.var(0) + floor
            logp[c] = (np.log(len(Xc) / len(y)) - 0.5 * float(np.sum(np.log(2 * np.pi * var)))
                       - 0.5 * float(np.sum((z - mu) ** 2 / var)))
        p = np.exp(logp - logp.max())
        return p / p.sum()
