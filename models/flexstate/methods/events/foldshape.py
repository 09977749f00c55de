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

__all__ = ["N_SHAPE", "N_ALL", "NAMES", "STAGES", "FoldWatch", "MaskTrack", "shape_features", "ShapeReadout",
           "StageRule", "StageReadout", "STAGE_NUMBERS", "STAGE_COLS", "object_masks", "plateaus"]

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
REF_FRAMES = 5              # frames that fix the threshold, the table and the flat object
LAST_GREY = 10              # frames whose grey levels tell the result's shading
STAGES = 3                  # the stages an early decision may come at: after 1, 2, 3 or more folds
STAGE_STILL = 15            # frames a plateau must have lasted before its stage is read (0.5 s at 30/s)
N_STAGE = 1 + N_SHAPE       # a stage's block: the frame it was reached at + 1 (0: not reached), its numbers
N_ALL = N_SHAPE + STAGES * N_STAGE     # an episode's numbers: the final ones, then every stage's


class MaskTrack:
    """The object's mask frame by frame, the same whether an episode comes at once (``train``)
    or a frame at a time (the daemon): the threshold and the table are fixed by the first
    frames (REF_FRAMES; until they are in, frames wait), then every frame costs one blur, one
    gain and one threshold. Keeps every mask (4 KiB a frame) and the last LAST_GREY frames'
    grey levels (the shading of the result)."""

    def __init__(self) -> None:
        self._masks = np.zeros((0, N, N), np.uint8)
        self.area: list[float] = []
        self._grey: list[np.ndarray] = []
        self._waiting: list[np.ndarray] = []
        self.thr = 0.0
        self.bright = True
        self.ref: np.ndarray | None = None
        self._table: np.ndarray | None = None

    def add(self, frame: np.ndarray) -> int:
        """One 64 x 64 uint8 frame; returns how many masks are known now."""
        x = cv2.GaussianBlur(np.asarray(frame).astype(np.float32), (5, 5), 1.0)
        if self.ref is None:
            self._waiting.append(x)
            if len(self._waiting) == REF_FRAMES:
                self._start()
            return len(self.area)
        self._push(x)
        return len(self.area)

    def flush(self) -> None:
        """The end of an episode shorter than REF_FRAMES: its frames set the threshold."""
        if self.ref is None and self._waiting:
            self._start()

    def _start(self) -> None:
        ref = np.median(np.stack(self._waiting), 0)
        self.thr = float(cv2.threshold(np.clip(ref, 0, 255).astype(np.uint8), 0, 255,
                                       cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0])
        above = ref > self.thr
        self.bright = bool(above.mean() <= 0.5)     # the object is the smaller side
        table = ~above if self.bright else above
        self._table = table if table.sum() >= 10 else np.ones_like(table)
        self.ref = ref
        self._table_ref = ref[self._table] + 1e-3
        for x in self._waiting:
            self._push(x)
        self._waiting = []

    def _push(self, x: np.ndarray) -> None:
        assert self.ref is not None and self._table is not None
        # The lamp's flicker: a gain fitted on the table as it was at the start.
        g = _median(x[self._table] / self._table_ref)
        x = x / np.maximum(g, 1e-3)
        m = (x > self.thr) if self.bright else (x < self.thr)
        T = len(self.area)
        if T == len(self._masks):
            self._masks = np.concatenate([self._masks, np.zeros_like(self._masks)]) if T else np.zeros((64, N, N), np.uint8)
        self._masks[T] = m
        self.area.append(np.count_nonzero(m) / m.size)
        self._grey.append(x)
        if len(self._grey) > LAST_GREY:
            del self._grey[0]

    @property
    def masks(self) -> np.ndarray:
        """(T, 64, 64) uint8, 1 on the object."""
        return self._masks[:len(self.area)]

    def majority(self, first: int, end: int) -> np.ndarray:
        """The mask of most frames in ``first:end`` (the median mask)."""
        return 2 * self._masks[first:end].sum(0, dtype=np.int32) >= end - first

    def grey(self) -> np.ndarray:
        """The last LAST_GREY frames' gain-corrected grey levels (n, 64, 64)."""
        return np.stack(self._grey)


def _median(v: np.ndarray) -> float:
    """``np.median`` of a 1-d array, by one partition (a third of its time)."""
    n = len(v)
    if n % 2:
        return float(np.partition(v, n // 2)[n // 2])
    p = np.partition(v, (n // 2 - 1, n // 2))
    return float((p[n // 2 - 1] + p[n // 2]) / 2)


def object_masks(small: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """(T, 64, 64) uint8 -> (masks (T, 64, 64) bool, the last LAST_GREY gain-corrected
    blurred frames, the threshold, whether the object is brighter than the table)."""
    track = MaskTrack()
    for f in small:
        track.add(f)
    track.flush()
    if not track.area:
        return np.zeros((0, N, N), bool), np.zeros((0, N, N), np.float32), track.thr, track.bright
    return track.masks.astype(bool), track.grey(), track.thr, track.bright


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


class FoldWatch:
    """One episode's folds as they happen: frame by frame, the mask (``MaskTrack``); at the
    first frame of a plateau that has lasted STAGE_STILL frames, the folds so far; when their
    count reaches a new stage (1, 2, 3 or more), that stage's numbers, read on the frames so
    far exactly as the final ones are read on all of them. ``shape_features`` runs an episode
    through it, so the numbers ``train`` fits on and those the daemon reads are the same."""

    def __init__(self) -> None:
        self.track = MaskTrack()
        self.stages = np.zeros((STAGES, N_STAGE))
        self._frame0: tuple[float, float, float, float] | None = None   # the flat object's frame
        self._m0: np.ndarray | None = None                               # and its mask
        self._steady = False
        self._folds = 0
        self._seen = 0
        self._flat: float | None = None

    def add(self, frame: np.ndarray) -> int | None:
        """One 64 x 64 uint8 frame; the stage (1..STAGES) reached at it, if one was."""
        known = self.track.add(frame)
        reached = None
        for t in range(self._seen, known):     # REF_FRAMES masks come at once, then one a frame
            reached = self._check(t) or reached
        self._seen = known
        return reached

    def _check(self, t: int) -> int | None:
        if t < STAGE_STILL:
            return None
        area = self.track.area
        seg = area[t - STAGE_STILL:t + 1]
        if self._flat is None:
            self._flat = float(np.mean(area[:REF_FRAMES]))
        flat = self._flat
        steady = max(seg) - min(seg) < PLATEAU_TOL * flat
        onset, self._steady = steady and not self._steady, steady
        if not onset or t + 1 != len(area):     # a stage is read on the frames so far only
            return None
        folds = len(self._read(t + 1)[1])
        if folds <= self._folds:
            return None
        self._folds = folds
        k = min(folds, STAGES)
        if self.stages[k - 1, 0]:
            return None
        self.stages[k - 1] = np.r_[float(t + 1), self.numbers(t + 1)]
        return k

    def _read(self, T: int) -> tuple[tuple[float, float, float, float] | None, list[tuple[float, float, float]]]:
        """The flat object's frame and the folds among the first T frames: (dx, dy of the
        vanished part, start of the plateau after it / T)."""
        track = self.track
        if self._frame0 is None:
            m0 = track.majority(0, REF_FRAMES)
            if m0.sum() < 10 or m0.mean() > 0.9:
                return None, []
            self._frame0, self._m0 = _upright(m0), m0
        cx, cy, angle, scale = self._frame0
        area = np.asarray(self.track.area[:T])
        flat = float(area[:REF_FRAMES].mean())
        runs = plateaus(area, flat)
        P = [track.majority(a, b) for a, b in runs]
        folds = []
        for k in range(1, len(P)):
            if abs(P[k - 1].mean() - P[k].mean()) > FOLD_DROP * flat:
                gone = _in_frame(P[k - 1], cx, cy, angle, scale) & ~_in_frame(P[k], cx, cy, angle, scale)
                if gone.any():
                    ys, xs = np.nonzero(gone)
                    folds.append((xs.mean() / N - 0.5, ys.mean() / N - 0.5, runs[k][0] / T))
        return self._frame0, folds

    def numbers(self, T: int | None = None) -> np.ndarray:
        """The N_SHAPE numbers (``NAMES``) of the first T frames (all: None); zeros where there
        is no object to read (too few frames, an empty or whole-frame mask)."""
        self.track.flush()
        T = len(self.track.area) if T is None else T
        if T < MIN_FRAMES:
            return np.zeros(N_SHAPE)
        frame0, folds = self._read(T)
        mT = self.track.majority(T - 10, T)
        if frame0 is None or mT.sum() < 5:
            return np.zeros(N_SHAPE)
        cx, cy, angle, scale = frame0
        F0, FT = _in_frame(self._m0, cx, cy, angle, scale), _in_frame(mT, cx, cy, angle, scale)
        if FT.sum() < 3 or F0.sum() < 3:
            return np.zeros(N_SHAPE)
        if folds:
            tops = [i for i, (dx, dy, _) in enumerate(folds) if dy < 0 and abs(dx) < abs(dy)]
            top_last = float(bool(tops) and tops[-1] == len(folds) - 1)
            last_dx, last_dy, last_at = abs(folds[-1][0]), folds[-1][1], folds[-1][2]
        else:
            top_last, last_dx, last_dy, last_at = 0.0, 0.0, 0.0, 1.0
        # The grey levels of the last frames read: those of frame T (the stage's) or the end's.
        grey = self.track.grey()[-LAST_GREY:].mean(0)[mT]
        bulk = float(np.median(grey))
        shaded = float(np.mean(np.abs(grey - bulk) > 12.0))
        spread = float(grey.std() / (abs(bulk - self.track.thr) + 1.0))
        outline = _outline(FT)
        return np.concatenate([outline, [outline[0] / max(float(F0.mean()), 1e-6), float(len(folds)), top_last,
                                         last_dy, last_dx, shaded, spread], _own(mT), [last_at]])


def shape_features(small: np.ndarray) -> np.ndarray:
    """The N_ALL numbers of one episode's frames at 64 x 64 (uint8): the final N_SHAPE
    (``NAMES``), then for each stage the frame it was reached at + 1 (0: not reached) and its
    N_SHAPE numbers then."""
    watch = FoldWatch()
    for f in np.asarray(small):
        watch.add(f)
    return np.r_[watch.numbers(), watch.stages.ravel()]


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

    # An episode's numbers may carry its stages (N_ALL wide: ``shape_features``): the final
    # N_SHAPE are classified, the stages give the early decisions (``StageRule``).
    stages_: StageRule | None = None

    def fit(self, X: np.ndarray, y: np.ndarray, n_actions: int, target: float | None = None) -> ShapeReadout:
        """``target``: the precision a stage's record must show (None: STAGE_TARGET)."""
        X = np.asarray(X, dtype=np.float64)
        if X.shape[1] == N_ALL:
            self.stages_ = StageRule().fit(X[:, N_SHAPE:], y, n_actions,
                                           STAGE_TARGET if target is None else target)
        super().fit(X[:, :N_SHAPE], y, n_actions)
        return self

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return super().predict_proba(np.asarray(features)[:N_SHAPE])

    def distance(self, features: np.ndarray) -> float:
        return super().distance(np.asarray(features)[:N_SHAPE])

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {**super().to_arrays(), **(self.stages_.to_arrays() if self.stages_ is not None else {})}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], n_actions: int) -> ShapeReadout:
        r = super().from_arrays(arrays, n_actions)
        assert isinstance(r, ShapeReadout)
        if f"{cls.PREFIX}.stage.tau" in arrays:       # absent: a file written before the stages
            r.stages_ = StageRule.from_arrays(arrays, n_actions)
        return r


# The probabilities a stage's threshold is chosen among (naive Bayes saturates: the record
# at each threshold, not the probability itself, says how often it is right).
STAGE_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999, 0.9999, 0.99999)
# The precision a stage's record must show: at 0.8 records of 10 + 10 episodes are right as often
# as they state, at 0.9 they state more (docs/results.md, "The folded shape").
STAGE_TARGET = 0.8
# What a stage is read by: how lopsided the shape is, the angle of its edge, whether the last
# fold came from the top, and how much of the flat object is left; the other numbers blurred
# the stage records (docs/results.md, "The folded shape": right 0.87 against 0.85, a right
# decision by 75 % on 0.40 against 0.36). Files written with all N_SHAPE numbers a stage
# still load and read them all.
STAGE_NUMBERS = ("asymmetry", "edge_angle", "top_last", "area_ratio")
STAGE_COLS = np.array([NAMES.index(n) for n in STAGE_NUMBERS])


class StageReadout(ShapeReadout):
    """A stage's read-out: a ``ShapeReadout`` of the STAGE_NUMBERS only."""

    N_NUMBERS = len(STAGE_NUMBERS)


class StageRule:
    """Early decisions of the folded shape: at the first plateau after 1, 2, 3 or more folds,
    that stage's numbers read by a ``ShapeReadout`` fitted on the training episodes' numbers at
    the same stage (progress through the fold, not the frame index, is the clock). A stage
    may decide an action only where its leave-one-out record does: the lowest threshold at
    which the training episodes it would have decided as that action were right with
    Laplace-corrected precision (right + 1) / (fired + 2) >= STAGE_TARGET (4 of 4 right at
    least); that precision is the decision's stated probability. An action a stage's record
    cannot vouch for (a fold that looks good so far is not yet a good fold) is never decided
    there. Measured in docs/results.md ("The folded shape").

    >>> rng = np.random.default_rng(0)
    >>> S = np.zeros((24, STAGES * N_STAGE))
    >>> S[:12, :N_STAGE] = np.r_[1.0, np.zeros(N_SHAPE)] + np.c_[np.zeros(12), rng.normal(0, 0.1, (12, N_SHAPE))]
    >>> S[12:, :N_STAGE] = np.r_[1.0, np.full(N_SHAPE, 3.0)] + np.c_[np.zeros(12), rng.normal(0, 1.0, (12, N_SHAPE))]
    >>> rule = StageRule().fit(S, np.r_[np.zeros(12, int), np.ones(12, int)], 2)
    >>> rule.decide(1, np.full(N_SHAPE, 3.0))[0], rule.decide(2, np.full(N_SHAPE, 3.0))
    (1, None)
    """

    def fit(self, S: np.ndarray, y: np.ndarray, n_actions: int, target: float = STAGE_TARGET) -> StageRule:
        S = np.asarray(S, dtype=np.float64).reshape(len(y), STAGES, N_STAGE)
        y = np.asarray(y, dtype=np.int64)
        self.n_actions = int(n_actions)
        self.cols_ = STAGE_COLS
        self.readouts: list[ShapeReadout | None] = []
        self.tau_ = np.full((STAGES, n_actions), 2.0)       # 2: never at this stage
        self.stated_ = np.zeros((STAGES, n_actions))
        for k in range(STAGES):
            rows = S[:, k, 0] > 0
            counts = np.bincount(y[rows], minlength=n_actions)
            if np.sum(counts >= 3) < 2:
                self.readouts.append(None)
                continue
            r = StageReadout().fit(S[rows, k, 1:][:, self.cols_], y[rows], n_actions)
            self.readouts.append(r)
            n = int(rows.sum())
            P = np.array([r._proba(r.X_[j], np.arange(n) != j) for j in range(n)])
            for c in range(n_actions):
                for g in STAGE_THRESHOLDS:
                    sel = (P.argmax(1) == c) & (P[:, c] >= g)
                    fired, right = int(sel.sum()), int(np.sum(sel & (r.y_ == c)))
                    if fired and (right + 1) / (fired + 2) >= target:
                        self.tau_[k, c], self.stated_[k, c] = g, (right + 1) / (fired + 2)
                        break
        return self

    def first(self, stages: np.ndarray) -> tuple[int, int, float] | None:
        """The first early decision an episode's stage blocks (STAGES * N_STAGE: ``shape_features``
        after the final N_SHAPE) give, in the order they were reached: (frame index, action,
        stated probability), or None. What the episode decides frame by frame, at once."""
        S = np.asarray(stages, dtype=np.float64).reshape(STAGES, N_STAGE)
        for k in sorted((k for k in range(STAGES) if S[k, 0] > 0), key=lambda k: S[k, 0]):
            said = self.decide(k + 1, S[k, 1:])
            if said is not None:
                return int(S[k, 0]) - 1, said[0], said[1]
        return None

    def decide(self, stage: int, numbers: np.ndarray) -> tuple[int, float] | None:
        """(action, stated probability) for a stage's numbers, or None: not at this stage."""
        r = self.readouts[stage - 1]
        if r is None:
            return None
        x = np.asarray(numbers, dtype=np.float64)[self.cols_]
        p = r.predict_proba(x)
        c = int(np.argmax(p))
        if p[c] < self.tau_[stage - 1, c] or r.is_novel(x):
            return None
        return c, float(self.stated_[stage - 1, c])

    @property
    def can_decide(self) -> bool:
        return bool(np.any(self.tau_ <= 1.0))

    def summary(self, actions: tuple[str, ...]) -> dict[str, dict[str, float]]:
        """``{"after 1 fold": {action: stated probability}, ...}``: what may be decided where."""
        names = [f"after {k} fold{'s' if k > 1 else ''}" + (" or more" if k == STAGES else "")
                 for k in range(1, STAGES + 1)]
        return {names[k]: {a: round(float(self.stated_[k, c]), 3) for c, a in enumerate(actions)
                           if self.tau_[k, c] <= 1.0} for k in range(STAGES)}

    def to_arrays(self) -> dict[str, np.ndarray]:
        q = ShapeReadout.PREFIX
        out = {f"{q}.stage.tau": self.tau_, f"{q}.stage.stated": self.stated_}
        for k, r in enumerate(self.readouts, 1):
            if r is not None:
                out.update({f"{q}.stage{k}.{name[len(q) + 1:]}": a for name, a in r.to_arrays().items()})
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], n_actions: int) -> StageRule:
        q = ShapeReadout.PREFIX
        rule = cls()
        rule.n_actions = int(n_actions)
        rule.tau_ = np.asarray(arrays[f"{q}.stage.tau"], np.float64)
        rule.stated_ = np.asarray(arrays[f"{q}.stage.stated"], np.float64)
        if rule.tau_.shape != (STAGES, n_actions) or rule.stated_.shape != (STAGES, n_actions) \
                or np.any(rule.stated_ < 0) or np.any(rule.stated_ > 1):
            raise ValueError(f"{q} stage arrays have inconsistent shapes or values")
        rule.readouts = []
        # The stages' width tells the layout: STAGE_NUMBERS, or every number (older files).
        widths = {np.shape(a)[1] for name, a in arrays.items() if name.startswith(f"{q}.stage") and name.endswith(".X")}
        if len(widths) > 1 or not widths <= {StageReadout.N_NUMBERS, N_SHAPE}:
            raise ValueError(f"{q} stage read-outs have widths {sorted(widths)}, need {StageReadout.N_NUMBERS} or {N_SHAPE}")
        full = widths == {N_SHAPE}
        reader, rule.cols_ = (ShapeReadout, np.arange(N_SHAPE)) if full else (StageReadout, STAGE_COLS)
        for k in range(1, STAGES + 1):
            own = {f"{q}.{name[len(f'{q}.stage{k}.'):]}": a for name, a in arrays.items()
                   if name.startswith(f"{q}.stage{k}.")}
            rule.readouts.append(reader.from_arrays(own, n_actions) if own else None)
            if rule.readouts[-1] is None and np.any(rule.tau_[k - 1] <= 1.0):
                raise ValueError(f"{q} stage {k} decides but has no read-out")
        return rule
