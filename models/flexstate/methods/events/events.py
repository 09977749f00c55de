"""Fold events: a read-out of the course of a manipulation that does not depend on its pace.

For scenes that are still between manipulations (the static preset: a person folds a T-shirt
on a table). flexstate's time-indexed read-out and the paper's HMM are near chance there
(docs/results.md): the person's pace puts the same fold at different frames, and what tells
a bad fold from a good one is the order and number of the folds, not what a frame at a given
time shows. This reader finds the folds in the camera's frames and describes the course with
four numbers:

1. **Hand-free stills.** A frame is still when its motion energy (mean absolute difference to
   the frame 3 back, at 64 x 64) is below 1.6 x the episode's 10th percentile; a run of >= 5
   still frames is hand-free when every stretch of the image border (4 cells deep, 8 stretches
   a side) looks as in the first or the last frames, or as in another still run with something
   crossing the border in between: a person's arms enter through the border and do not rest
   in the same place twice with a reach between, the shirt's parts at the border change
   seldom.
2. **Folds.** Between two consecutive hand-free stills the object changed where more than 12
   grey levels differ; a change is a fold when it covers more than a tenth of the largest.
3. The four numbers: how many folds; where among them the largest change comes (0 first, 1
   last: the top fold of a T-shirt comes last); how many changes began with no arm at the
   border (a flap settling by itself: pressed flat only later); and the largest undoing
   within one fold (the changed region went back towards its old grey values after leaving
   them: a fold lifted, dropped back and done again).
4. **"I don't know."** An episode whose numbers lie far from every training episode's
   (``NOVELTY_K``) is novel: its final decision is ``unknown``.

The classifier is three nearest neighbours (distance-weighted) on the standardised numbers:
a model is its training episodes' numbers, data only. Its decision's probability is the
leave-one-out precision of the answered action on the training episodes ((right + 1) /
(answered + 2)); what it gets is in docs/results.md ("The fold events"). ``flexstate train``
serves it only where its leave-one-out balanced accuracy reaches ``CHOOSE_AT``.
"""

from __future__ import annotations

import cv2
import numpy as np

from flexstate.methods.flex.silhouette import SIZE, reduce_frame

__all__ = ["SIDE", "CHOOSE_AT", "N_FEATURES", "small_frames", "event_features", "hand_free_stills", "EventReadout"]

SIDE = SIZE           # frames are read at SIDE x SIDE (64, as the silhouettes)
BORDER = 4            # cells of the border watched for arms
N_SEG = 8             # stretches a side
STILL_K = 1.6         # still: motion energy below STILL_K x the episode's 10th percentile
MIN_STILL = 5         # frames of a still run
LAG = 3               # motion energy against the frame LAG back
CHANGED = 12.0        # grey levels of a changed cell
FOLD_SHARE = 0.1      # a change is a fold when it covers this share of the largest
K_NOISE = 5.0         # a border stretch matches within K_NOISE x its noise + 0.5 grey levels
K_NEIGHBOURS = 3
# An episode is novel when its standardised numbers lie farther from every training episode
# than NOVELTY_K x the 95th percentile of the training episodes' leave-one-out nearest
# distances (at least 0.5): on the static simulator's test episodes 1-2 % are (20 halvings of
# three sets). Against seed 1's 20 episodes (95th percentile 2.95): numbers of no fold lie
# 3.8 x out (flagged), of one fold 2.9 x and of eight folds 2.85 x (not flagged at 3): the
# flag catches gross differences only.
NOVELTY_K = 3.0
# Leave-one-out balanced accuracy at which train serves this reader. With the labels shuffled
# (no signal; 400 draws from the static simulator's sets) it reaches 0.7 on 11 % of 5 + 5
# training sets and 6-7 % of 10 + 10; with the real labels on 68-93 % and 100 % (0.75: 3 %
# false, 37-75 % true at 5 + 5).
CHOOSE_AT = 0.7
N_FEATURES = 4
NAMES = ("folds", "largest_at", "unaided", "undone")


def small_frames(frames: np.ndarray) -> np.ndarray:
    """(T, H, W) uint8 -> (T, SIDE, SIDE) uint8 area means (what the reader keeps), by the
    silhouettes' reduction (``silhouette.reduce_frame``: exact halvings first, 3 x faster)."""
    return np.stack([reduce_frame(f) for f in frames]) if len(frames) else np.zeros((0, SIDE, SIDE), np.uint8)


def _border(img: np.ndarray) -> np.ndarray:
    """Mean grey of each border stretch: (..., SIDE, SIDE) -> (4 * N_SEG, ...)."""
    n = img.shape[-1]
    w = n // N_SEG
    out = []
    for j in range(0, n, w):
        out += [img[..., :BORDER, j:j + w].mean((-1, -2)), img[..., -BORDER:, j:j + w].mean((-1, -2)),
                img[..., j:j + w, :BORDER].mean((-1, -2)), img[..., j:j + w, -BORDER:].mean((-1, -2))]
    return np.array(out)


def _prepare(small: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blurred frames with the lamp's flicker divided out (a gain fitted on the border), and
    the motion energy of each frame."""
    x = np.stack([cv2.GaussianBlur(f.astype(np.float32), (5, 5), 1.0) for f in small])
    ring = np.zeros(x.shape[1:], bool)
    ring[:BORDER] = ring[-BORDER:] = True
    ring[:, :BORDER] = ring[:, -BORDER:] = True
    ref = x[:10].mean(0)[ring] + 1e-3
    x = x / np.median(x[:, ring] / ref, axis=1)[:, None, None]
    a = np.abs(x[LAG:] - x[:-LAG]).mean((1, 2)) if len(x) > LAG else np.zeros(0, np.float32)
    a = np.concatenate([np.repeat(a[:1], min(LAG, len(x))), a]) if len(a) else np.zeros(len(x))
    return x, a


def hand_free_stills(x: np.ndarray, a: np.ndarray) -> list[tuple[int, int]]:
    """The hand-free still runs ``(first, end)`` of prepared frames ``x`` with motion energy ``a``."""
    still = a < STILL_K * np.quantile(a, 0.1)
    cand: list[tuple[int, int]] = []
    t = 0
    while t < len(x):
        if still[t]:
            u = t
            while u < len(x) and still[u]:
                u += 1
            if u - t >= MIN_STILL:
                cand.append((t, u))
            t = u
        else:
            t += 1
    if not cand:
        return []
    # A run's border from its middle half: an arm still leaving at its start is not in it.
    V = np.array([_border(x[t + (u - t) // 4:u - (u - t) // 4].mean(0)) for t, u in cand])
    t, u = cand[0]
    h = (t + u) // 2
    noise = float(np.abs(_border(x[t:h].mean(0)) - _border(x[h:u].mean(0))).mean()) + 0.05 if u - t >= 2 else 0.5
    tol = K_NOISE * noise + 0.5
    ends = (_border(x[:10].mean(0)), _border(x[-10:].mean(0)))
    S = _border(x).T                                                   # (frames, stretches)

    def passed(r: int, q: int) -> bool:
        # Something crossed the border between runs r and q (an arm came and went): two runs
        # of one arm resting in place are not two hand-free stills.
        lo, hi = sorted((r, q))
        between = S[cand[lo][1]:cand[hi][0]]
        return bool(len(between)) and float(np.minimum(np.abs(between - V[r]), np.abs(between - V[q])).max()) >= tol

    runs = []
    for r in range(len(cand)):
        at_end = float(np.max(np.minimum(np.abs(V[r] - ends[0]), np.abs(V[r] - ends[1]))))
        match = at_end < tol or any(float(np.abs(V[q] - V[r]).max()) < tol and passed(r, q)
                                    for q in range(len(cand)) if q != r)
        if match:
            runs.append(cand[r])
    return runs


def event_features(small: np.ndarray) -> np.ndarray:
    """The four numbers (NAMES) of one episode's frames at SIDE x SIDE (uint8)."""
    if len(small) < 2 * MIN_STILL:
        return np.zeros(N_FEATURES)
    x, a = _prepare(small)
    runs = hand_free_stills(x, a)
    H = [x[t:u].mean(0) for t, u in runs]
    area, unaided, undone = [], 0, 0.0
    for k in range(1, len(H)):
        e0, s1 = runs[k - 1][1], runs[k][0]
        d = np.abs(H[k] - H[k - 1])
        R = d > CHANGED
        area.append(float(R.mean()))
        if s1 <= e0:
            continue
        # An arm at the border: a stretch unlike both stills around it.
        S = _border(x[e0:s1]).T
        busy = np.minimum(np.abs(S - _border(H[k - 1])), np.abs(S - _border(H[k]))).max(1) > K_NOISE * 0.1 + 0.5
        if (np.argmax(busy) if busy.any() else s1 - e0) >= LAG:
            unaided += 1
        if R.sum() >= 5:
            p = np.minimum(np.abs(x[e0:s1][:, R] - H[k - 1][R]).mean(1) / (d[R].mean() + 1e-6), 1.0)
            undone = max(undone, float((np.maximum.accumulate(p) - p).max()))
    if not area:
        return np.zeros(N_FEATURES)
    ch = np.array(area)
    folds = ch[ch > FOLD_SHARE * ch.max()]
    at = int(np.argmax(folds)) / max(len(folds) - 1, 1)
    return np.array([float(len(folds)), at, float(unaided), undone])


class EventReadout:
    """Distance-weighted K_NEIGHBOURS nearest neighbours on standardised event numbers.

    >>> X = np.array([[5, 1, 0, .05], [5, 1, 0, .08], [5, .9, 0, .06], [5, 1, 0, .07],   # good: alike
    ...               [4, 0, 0, .6], [5, .5, 1, .1], [5, .5, 0, .5], [4, .3, 0, .4]])   # bad: each its own way
    >>> r = EventReadout().fit(X, np.array([0, 0, 0, 0, 1, 1, 1, 1]), 2)
    >>> int(np.argmax(r.predict_proba(np.array([5, 1, 0, .07])))), r.loo_balanced_accuracy_, r.loo_pred_.tolist()
    (0, 0.75, [0, 0, 0, 0, 1, 0, 0, 1])
    """

    def fit(self, X: np.ndarray, y: np.ndarray, n_actions: int, target: float | None = None) -> EventReadout:
        """``target``: the early decisions' precision, for readers that make them (not this one)."""
        X = np.asarray(X, dtype=np.float64)
        self.y_ = np.asarray(y, dtype=np.int64)
        self.n_actions = int(n_actions)
        self.mu_ = X.mean(0)
        self.sd_ = X.std(0)
        self.sd_[self.sd_ < 1e-9] = 1.0
        self.X_ = (X - self.mu_) / self.sd_
        # Leave one out: the estimate train chooses by and the decisions' probability.
        pred = np.array([int(np.argmax(self._proba(self.X_[i], np.arange(len(y)) != i))) for i in range(len(y))])
        self.loo_pred_ = pred
        recalls = [float(np.mean(pred[self.y_ == c] == c)) for c in range(self.n_actions) if np.any(self.y_ == c)]
        self.loo_balanced_accuracy_ = round(float(np.mean(recalls)), 4)
        self.precision_ = np.array([(np.sum((pred == c) & (self.y_ == c)) + 1) / (np.sum(pred == c) + 2)
                                    for c in range(self.n_actions)])
        D = np.sqrt(((self.X_[:, None] - self.X_[None]) ** 2).sum(-1))
        np.fill_diagonal(D, np.inf)
        nearest = D.min(1) if len(y) > 1 else np.zeros(1)
        self.novelty_ = np.array([NOVELTY_K * max(float(np.quantile(nearest, 0.95)), 0.5)])
        return self

    def _proba(self, z: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        X, y = (self.X_, self.y_) if keep is None else (self.X_[keep], self.y_[keep])
        d = np.sqrt(((X - z) ** 2).sum(1))
        near = np.argsort(d, kind="stable")[:K_NEIGHBOURS]
        w = 1.0 / np.maximum(d[near], 1e-9)
        p = np.bincount(y[near], weights=w, minlength=self.n_actions)
        return p / p.sum()

    @property
    def wins(self) -> bool:
        """Whether ``flexstate train`` serves this reader (and ``evaluate`` reads a split with
        it): its leave-one-out balanced accuracy reaches CHOOSE_AT."""
        return self.loo_balanced_accuracy_ >= CHOOSE_AT

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return self._proba((np.asarray(features, dtype=np.float64) - self.mu_) / self.sd_)

    def distance(self, features: np.ndarray) -> float:
        """The standardised distance to the nearest training episode."""
        z = (np.asarray(features, dtype=np.float64) - self.mu_) / self.sd_
        return float(np.sqrt(((self.X_ - z) ** 2).sum(1)).min())

    def is_novel(self, features: np.ndarray) -> bool:
        return self.distance(features) > float(self.novelty_[0])

    # The model file's arrays: PREFIX.<name>, N_NUMBERS numbers an episode, at least MIN_KEPT
    # episodes (a subclass with another classifier sets its own: flexstate.methods.events.foldshape).
    PREFIX, N_NUMBERS, MIN_KEPT = "events", N_FEATURES, K_NEIGHBOURS

    def to_arrays(self) -> dict[str, np.ndarray]:
        q = self.PREFIX
        return {f"{q}.X": self.X_, f"{q}.y": self.y_, f"{q}.mu": self.mu_, f"{q}.sd": self.sd_,
                f"{q}.precision": self.precision_, f"{q}.loo_pred": self.loo_pred_, f"{q}.novelty": self.novelty_}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], n_actions: int) -> EventReadout:
        q, d = cls.PREFIX, cls.N_NUMBERS
        r = cls()
        r.X_, r.y_ = np.asarray(arrays[f"{q}.X"], np.float64), np.asarray(arrays[f"{q}.y"], np.int64)
        r.mu_, r.sd_ = np.asarray(arrays[f"{q}.mu"], np.float64), np.asarray(arrays[f"{q}.sd"], np.float64)
        r.precision_ = np.asarray(arrays[f"{q}.precision"], np.float64)
        r.loo_pred_ = np.asarray(arrays[f"{q}.loo_pred"], np.int64)
        r.novelty_ = np.asarray(arrays[f"{q}.novelty"], np.float64)
        r.n_actions = int(n_actions)
        n = len(r.y_)
        if r.X_.shape != (n, d) or r.mu_.shape != (d,) or r.sd_.shape != (d,) \
                or r.precision_.shape != (n_actions,) or r.loo_pred_.shape != (n,) or r.novelty_.shape != (1,):
            raise ValueError(f"{q} read-out arrays have inconsistent shapes")
        if n < cls.MIN_KEPT or r.y_.min() < 0 or r.y_.max() >= n_actions or np.any(r.sd_ <= 0) or r.novelty_[0] <= 0:
            raise ValueError(f"{q} read-out arrays are out of range")
        recalls = [float(np.mean(r.loo_pred_[r.y_ == c] == c)) for c in range(n_actions) if np.any(r.y_ == c)]
        r.loo_balanced_accuracy_ = round(float(np.mean(recalls)), 4)
        return r
