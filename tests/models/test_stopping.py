"""flexstate.methods.stopping: the streak one frame at a time against whole traces, the first
decision, the fewest decisions a rule is chosen on, the binomial interval."""

from __future__ import annotations

import numpy as np
import pytest

from flexstate.methods.stopping import (
    StoppingRule,
    Streak,
    _first,
    _streaks,
    clopper_pearson,
    first_decision,
    min_decisions,
)


def test_clopper_pearson_known_values():
    assert clopper_pearson(24, 24)[0] == pytest.approx(0.025 ** (1 / 24))     # two-sided: k = n
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(0.187, abs=1e-3) and hi == pytest.approx(0.813, abs=1e-3)
    assert clopper_pearson(0, 0) == (0.0, 1.0)


def test_stopping_rule_first_decision():
    p = np.array([[0.5, 0.5], [0.95, 0.05], [0.95, 0.05], [0.1, 0.9], [0.05, 0.95],
                  [0.05, 0.95], [0.05, 0.95]])
    assert StoppingRule(0.9, k=2, min_frames=1).first_decision(p) == (2, 0)
    assert StoppingRule(0.9, k=3, min_frames=1).first_decision(p) == (5, 1)
    assert StoppingRule(0.9, k=2, min_frames=7).first_decision(p) == (6, 1)
    assert StoppingRule(2.0).first_decision(p) is None


def _first_by_loop(p, thr, k, m, blocked=None):
    """The stopping rule frame by frame, as FlexEpisode.step runs it (the reference)."""
    streak, leader = 0, -1
    for t in range(len(p)):
        if np.isnan(p[t, 0]) or (blocked is not None and blocked[t]):
            return None
        a = int(np.argmax(p[t]))
        if p[t, a] >= thr:
            streak, leader = (streak + 1 if a == leader else 1), a
        else:
            streak, leader = 0, -1
        if t + 1 >= m and streak >= k:
            return t, a
    return None


def test_the_online_streak_counts_what_the_batch_streaks_count():
    """``Streak`` (both episode readers' rule, one frame at a time) against ``_streaks``
    (the stopping rule's choice over whole traces), leader changes and dips included."""
    rng = np.random.default_rng(3)
    p0 = np.clip(0.5 + np.cumsum(rng.normal(0, 0.1, (40, 50)), 1), 0, 1)
    P = np.stack([p0, 1 - p0], 2)
    for thr in (0.55, 0.8, 0.95):
        streak, lead = _streaks(P, thr)
        for i in range(len(P)):
            s = Streak()
            got = [s.update(int(np.argmax(P[i, t])), float(P[i, t].max()) >= thr) for t in range(P.shape[1])]
            assert got == streak[i].tolist()
    assert streak.max() > 5 and (streak == 0).any()


def test_vectorised_first_decisions_equal_the_frame_by_frame_rule():
    rng = np.random.default_rng(7)
    p0 = np.clip(0.5 + np.cumsum(rng.normal(0, 0.08, (60, 30)), 1), 0, 1)
    P = np.stack([p0, 1 - p0], 2)
    P[::7, 22:] = np.nan                      # some episodes end early
    blocked = np.zeros((60, 30), bool)
    blocked[1::5, 12:] = True                 # novel from frame 12 on
    n_some = 0
    for thr in (0.6, 0.9, 0.97):
        streak, lead = _streaks(P, thr)
        for k, m in ((1, 1), (3, 10), (5, 4)):
            for blk in (None, blocked):
                t, a = _first(streak, lead, k, m, blk)
                for i in range(len(P)):
                    want = _first_by_loop(P[i], thr, k, m, None if blk is None else blk[i])
                    assert (t[i], a[i]) == ((-1, a[i]) if want is None else want)
                    assert first_decision(P[i], thr, k, m, None if blk is None else blk[i]) == want
                    n_some += want is not None
    assert n_some > 100       # the traces do fire, often


@pytest.mark.parametrize("target", [0.5, 0.6, 0.8, 0.85, 0.9, 0.93, 0.95, 0.99])
def test_min_decisions_is_the_fewest_perfect_record_that_shows_the_target(target):
    from scipy.stats import beta

    n = min_decisions(target)
    # brute force: the smallest n whose n-of-n record puts >= 80 % posterior mass above the
    # target (uniform prior: Beta(n + 1, 1)), never below the floor of 10
    brute = next(m for m in range(10_000) if beta.sf(target, m + 1, 1) >= 0.8)
    assert n == max(10, brute)
    assert (min_decisions(0.9), min_decisions(0.95)) == (15, 31)


@pytest.mark.parametrize("bad", [0.0, 1.0, 1.5, -0.1])
def test_min_decisions_refuses_a_target_outside_0_1(bad):
    with pytest.raises(ValueError, match="target"):
        min_decisions(bad)
