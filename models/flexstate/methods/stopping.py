"""The stopping rule every method decides early with: fire once the leading action's belief
has held ``>= threshold`` for ``k`` processed frames in a row, not before ``min_frames``.

``Streak`` counts that streak one frame at a time (both episode readers: the paper's
``EarlyDecision``, flex's ``FlexEpisode``); ``first_decisions`` counts the same over whole
belief traces at once (the evaluation, the rule's choice; tested equal). ``StoppingRule`` is
a fitted rule: flex chooses its threshold and earliest frame on cross-validated beliefs at a
target precision (``min_decisions``, ``clopper_pearson``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MIN_FIRED", "CREDIBILITY", "Streak", "StoppingRule", "clopper_pearson", "first_decision",
           "first_decisions", "min_decisions"]

MIN_FIRED = 10                # a rule is only chosen on at least this many cross-validated decisions ...
CREDIBILITY = 0.8             # ... and on enough that a perfect record shows the target this credibly


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact two-sided (1 - alpha) interval for a binomial proportion k / n."""
    from scipy.stats import beta

    if n == 0:
        return 0.0, 1.0
    lo = 0.0 if k == 0 else float(beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lo, hi


def min_decisions(target: float) -> int:
    """The fewest cross-validated decisions a stopping rule is chosen on: MIN_FIRED, or the
    fewest n for which n right of n shows precision >= ``target`` with probability
    CREDIBILITY (uniform prior: P = 1 - target^(n+1)), whichever is more: 15 at 0.9, 31 at
    0.95. Fewer, all right out of fold, were not right on new episodes (docs/results.md,
    *Small choices in flex's code, measured*).

    >>> min_decisions(0.9), min_decisions(0.95), min_decisions(0.6)
    (15, 31, 10)
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"target {target} must be in (0, 1)")
    n = 0
    while target ** (n + 1) > 1.0 - CREDIBILITY:     # counted, not solved: no rounding at the boundary
        n += 1
    return max(MIN_FIRED, n)


class Streak:
    """The stopping rule's streak one frame at a time: how many processed frames in a row the
    same leader has held its belief ``>= threshold`` (``above``). The online form of
    ``_streaks``, which counts the same for whole traces at once (tested equal); both episode
    readers (``FlexEpisode``, the paper's ``EarlyDecision``) count with it."""

    __slots__ = ("count", "leader")

    def __init__(self) -> None:
        self.count, self.leader = 0, -1

    def update(self, leader: int, above: bool) -> int:
        if above:
            self.count = self.count + 1 if leader == self.leader else 1
            self.leader = leader
        else:
            self.count, self.leader = 0, -1
        return self.count


def _streaks(proba: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """For beliefs (N, T, A): how many frames in a row each episode's leader has held
    ``>= threshold`` (N, T), and the leader (N, T), for every episode at once (a NaN frame,
    past an episode's end, breaks a streak). The stopping rule's batch form, with ``_first``;
    ``Streak`` counts the same one frame at a time."""
    N, T, _ = proba.shape
    lead = np.argmax(np.nan_to_num(proba, nan=-1.0), 2)
    above = np.take_along_axis(proba, lead[..., None], 2)[..., 0] >= threshold
    streak = np.zeros((N, T), int)
    run, prev = np.zeros(N, int), np.full(N, -1)
    for t in range(T):
        now = above[:, t]
        run = np.where(now, np.where(lead[:, t] == prev, run + 1, 1), 0)
        prev = np.where(now, lead[:, t], -1)
        streak[:, t] = run
    return streak, lead


def _first(streak: np.ndarray, lead: np.ndarray, k: int, min_frames: int,
           blocked: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per episode the first time (or -1) a streak of ``k`` stands at or after ``min_frames``
    frames, never at or after a ``blocked`` frame (N, T; novel is for good), and the action
    then."""
    ok = streak >= k
    ok[:, :max(min_frames - 1, 0)] = False
    if blocked is not None:
        ok &= ~np.logical_or.accumulate(blocked, axis=1)
    t = np.where(ok.any(1), np.argmax(ok, 1), -1)
    return t, lead[np.arange(len(t)), np.maximum(t, 0)]


def first_decisions(proba: np.ndarray, threshold: float, k: int, min_frames: int,
                    blocked: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For belief traces (N, T, A) (NaN past an episode's end): per episode the first time
    index (-1: never) the argmax belief holds ``>= threshold`` for ``k`` consecutive frames,
    not before ``min_frames`` frames, never at or after a ``blocked`` frame (N, T), and the
    action then."""
    return _first(*_streaks(proba, threshold), k, min_frames, blocked)


def first_decision(trace: np.ndarray, threshold: float, k: int, min_frames: int,
                   blocked: np.ndarray | None = None) -> tuple[int, int] | None:
    """``first_decisions`` of one (T, A) trace: (time index, action), or None."""
    t, a = first_decisions(np.asarray(trace, float)[None], threshold, k, min_frames,
                           None if blocked is None else np.asarray(blocked, bool)[None])
    return None if t[0] < 0 else (int(t[0]), int(a[0]))


@dataclass(frozen=True)
class StoppingRule:
    """Fire when the calibrated belief holds >= threshold for k frames, not before
    min_frames; ``threshold`` > 1 means never early (only the final decision)."""

    threshold: float
    k: int = 3
    min_frames: int = 10

    def first_decision(self, proba: np.ndarray) -> tuple[int, int] | None:
        """(time index, action) of the first decision on a (T, A) belief trace, or None."""
        return first_decision(proba, self.threshold, self.k, self.min_frames)

    @classmethod
    def choose(cls, proba: np.ndarray, y: np.ndarray, target: float, *, k: int = 3,
               min_frames: int = 10, repeats: int = 1) -> tuple[StoppingRule, dict[str, float]]:
        """The rule (threshold, earliest frame) chosen on cross-validated beliefs (N, T, A):
        the threshold is never below the target (a calibrated belief of p is right with
        probability p; lower thresholds that looked right on the training episodes were not
        on new ones: docs/results.md, *Small choices in flex's code, measured*); among the pairs that
        fire on at least ``min_decisions(target)`` episodes and whose decisions are right with
        Laplace-corrected precision (right + 1) / (fired + 2) >= target, the one with the most right decisions, each
        worth more the earlier it comes (1 - t/T); none at all (threshold 2: only the final
        decision) when no pair qualifies. ``repeats``: the rows are that many cross-validations
        of the same episodes stacked; counts are per episode (divided by it)."""
        N, T = proba.shape[:2]
        lengths = np.sum(~np.isnan(proba[:, :, 0]), 1)
        best: tuple[float, StoppingRule, dict[str, float]] | None = None
        need = min_decisions(target)
        starts = sorted({min_frames, *range(min_frames, T, max(1, T // 16))})
        thresholds = [float(round(v, 4)) for v in np.r_[np.arange(target, 0.99, 0.01), 0.99, 0.995]]
        streaks = {thr: _streaks(proba, thr) for thr in thresholds}
        for t_min in starts:
            for thr in thresholds:
                rule = cls(thr, k, int(t_min))
                streak, lead = streaks[thr]
                when_t, action = _first(streak, lead, k, int(t_min))
                decided = np.flatnonzero(when_t >= 0)
                fired = len(decided)
                frac = (when_t[decided] + 1) / lengths[decided]
                hit = action[decided] == y[decided]
                right = int(hit.sum())
                value = sum((1.0 - frac[hit]).tolist())      # in episode order, as a loop adds
                f, r = fired / repeats, right / repeats
                if f < need or (r + 1) / (f + 2) < target:
                    continue
                if best is None or value > best[0] + 1e-12:
                    lo, hi = clopper_pearson(round(r), round(f))
                    best = (value, rule, {"precision": right / fired, "precision_low": lo,
                                          "precision_high": hi, "fired": fired / N, "right": round(r, 1),
                                          "n_fired": round(f, 1), "earliness": float(np.mean(frac)),
                                          "n": N // repeats, "repeats": repeats, "min_decisions": need})
        if best is None:
            return cls(2.0, k, min_frames), {"precision": float("nan"), "fired": 0.0, "n_fired": 0,
                                             "right": 0, "earliness": 1.0, "n": N // repeats, "repeats": repeats,
                                             "precision_low": 0.0, "precision_high": 1.0, "min_decisions": need}
        return best[1], best[2]
