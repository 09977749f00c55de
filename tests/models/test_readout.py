"""flexstate.methods.flex.readout against plain references and on sequences of known separability."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression

from flexstate.methods.flex.readout import TimeReadout, fit_logistic
from flexstate.methods.stopping import StoppingRule, clopper_pearson

T, D = 40, 4


def _objective(W, b, X, y, C):
    z = X @ W.T + b
    z = z - z.max(1, keepdims=True)
    lp = z - np.log(np.exp(z).sum(1, keepdims=True))
    return C * -lp[np.arange(len(y)), y].sum() + 0.5 * (W * W).sum()


@pytest.mark.parametrize("C", [0.1, 1.0, 10.0])
def test_fit_logistic_matches_sklearn_multinomial_on_three_classes(C):
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 1.5, (3, 5))
    y = rng.integers(0, 3, 150)
    X = centres[y] + rng.normal(0, 1, (150, 5))
    W, b = fit_logistic(X, y, 3, C)
    ref = LogisticRegression(C=C, tol=1e-12, max_iter=20_000).fit(X, y)
    np.testing.assert_allclose(W, ref.coef_, atol=1e-5)
    # intercepts are defined up to a common shift (unpenalised, softmax): compare centred
    np.testing.assert_allclose(b - b.mean(), ref.intercept_ - ref.intercept_.mean(), atol=1e-5)
    assert _objective(W, b, X, y, C) <= _objective(ref.coef_, ref.intercept_, X, y, C) + 1e-8


def _sequences(rng, n, signal, t0=0, t1=T, noise=1.0):
    """n sequences (T, D) with labels 0/1: feature 0 moves by +-signal from time t0 to t1."""
    y = np.arange(n) % 2
    seqs = []
    for yi in y:
        x = rng.normal(0, noise, (T, D))
        x[t0:t1, 0] += signal * (2 * yi - 1)
        seqs.append(x)
    return seqs, y


def _beliefs(r: TimeReadout, seqs) -> np.ndarray:
    out = np.empty((len(seqs), T, r.n_actions))
    for i, s in enumerate(seqs):
        st = r.new_state()
        for t, x in enumerate(s):
            out[i, t] = r.step(st, x)[0]
    return out


def test_pure_noise_stays_near_uniform_and_no_rule_fires_often():
    rng = np.random.default_rng(1)
    seqs, y = _sequences(rng, 40, signal=0.0)
    r = TimeReadout(n_actions=2).fit(seqs, y)
    test, _ = _sequences(rng, 60, signal=0.0)
    P = _beliefs(r, test)
    assert np.abs(P[:, :, 0] - 0.5).mean() < 0.05
    assert np.abs(P[:, -1, 0] - 0.5).max() < 0.25
    rule, est = StoppingRule.choose(r.oof_proba_, y, 0.9, min_frames=4)
    fired = sum(rule.first_decision(p) is not None for p in P)
    assert rule.threshold > 1 or fired <= 0.1 * len(test)


def test_signal_from_t0_early_decisions_come_after_it_and_meet_the_target():
    t0 = 20
    rng = np.random.default_rng(2)
    seqs, y = _sequences(rng, 48, signal=1.0, t0=t0)
    r = TimeReadout(n_actions=2).fit(seqs, y)
    rule, est = StoppingRule.choose(r.oof_proba_, y, 0.9, min_frames=4)
    assert rule.threshold <= 1, "a clear signal must give an early rule"
    assert est["precision"] >= 0.9 - 1e-9
    # before t0 nothing is known: the evidence weights are (about) zero there
    assert np.all(r.q_[:t0 - 4] == 0) and r.q_[t0 + 2:].max() > 0
    test, yt = _sequences(rng, 200, signal=1.0, t0=t0)
    P = _beliefs(r, test)
    decisions = [rule.first_decision(p) for p in P]
    fired = [(d, yi) for d, yi in zip(decisions, yt, strict=True) if d is not None]
    assert len(fired) >= 0.5 * len(test)
    times = np.array([d[0] for d, _ in fired])
    assert times.min() >= t0 - 3 and np.median(times) >= t0
    right = sum(d[1] == yi for d, yi in fired)
    lo, hi = clopper_pearson(right, len(fired))
    assert hi >= 0.9, f"{right}/{len(fired)} right: below 0.9 beyond what the sample allows"


def test_final_beliefs_are_calibrated_on_fresh_sequences():
    rng = np.random.default_rng(3)
    # a weak signal over a few frames: final beliefs spread between 0.5 and 1
    seqs, y = _sequences(rng, 48, signal=0.7, t0=10, t1=16)
    r = TimeReadout(n_actions=2).fit(seqs, y)
    test, yt = _sequences(rng, 400, signal=0.7, t0=10, t1=16)
    final = _beliefs(r, test)[:, -1]
    claimed = final.max(1)
    acc = float(np.mean(final.argmax(1) == yt))
    assert 0.6 < acc < 0.99, "the problem must be neither hopeless nor trivial for this test"
    assert claimed.std() > 0.03
    lo, hi = clopper_pearson(int(round(acc * len(yt))), len(yt))
    assert lo - 0.05 <= claimed.mean() <= hi + 0.05


def test_repeated_cross_validation_stacks_assignments_and_counts_episodes():
    rng = np.random.default_rng(2)
    seqs, y = _sequences(rng, 36, signal=1.0, t0=15)
    five = TimeReadout(n_actions=2, n_repeats=5).fit(seqs, y)
    assert five.oof_proba_.shape == (5 * 36, five.horizon, 2)
    np.testing.assert_array_equal(five.oof_y_, np.tile(y, 5))
    rule, est = StoppingRule.choose(five.oof_proba_, five.oof_y_, 0.9, min_frames=4, repeats=5)
    assert est["n"] == 36 and est["n_fired"] <= 36 and rule.threshold <= 1
    assert est["precision"] >= 0.9 - 1e-9


def test_a_perfect_record_on_too_few_episodes_chooses_no_rule():
    # A signal so clear that every out-of-fold belief is right: with 12 training episodes
    # (fewer than min_decisions(0.9) = 15) no rule is chosen, with 16 one is.
    rng = np.random.default_rng(4)
    for n, fires in ((12, False), (16, True)):
        seqs, y = _sequences(rng, n, signal=4.0, t0=5)
        r = TimeReadout(n_actions=2, n_folds=4).fit(seqs, y)
        P = r.oof_proba_
        assert np.all(P[:, -1].argmax(1) == y), "the record must be perfect for this test"
        rule, est = StoppingRule.choose(P, y, 0.9, min_frames=4)
        assert est["min_decisions"] == 15 and est["n"] == n
        assert (rule.threshold <= 1) is fires, (n, rule, est)
        if fires:
            assert est["n_fired"] >= 15 and est["precision"] == 1.0


@pytest.mark.parametrize("bad", [0, -1, True, 2.0, "5"])
def test_cv_repeats_must_be_a_positive_integer(bad):
    from flexstate.config import FlexConfig
    from flexstate.errors import ConfigError

    with pytest.raises(ConfigError, match="cv_repeats"):
        FlexConfig(cv_repeats=bad)


def test_velocity_features_by_hand():
    """Each lag's change against the frame that many steps back, the first frame before it."""
    from flexstate.methods.flex.readout import velocity_features

    f = np.array([[0.0], [1.0], [3.0], [6.0], [10.0]])
    v = velocity_features(f, (1, 3))
    np.testing.assert_array_equal(v[:, 0], [0, 1, 3, 6, 10])
    np.testing.assert_array_equal(v[:, 1], [0, 1, 2, 3, 4])        # f_t - f_{t-1}
    np.testing.assert_array_equal(v[:, 2], [0, 1, 3, 6, 9])        # f_t - f_{t-3}, f_0 before t = 3


def _novel_share(r: TimeReadout, seqs) -> float:
    out = 0
    for s in seqs:
        st = r.new_state()
        out += max(r.step(st, x)[1] for x in s) > 1.0
    return out / len(seqs)


def test_a_minority_of_training_episodes_from_another_scene_is_not_novel(monkeypatch):
    """A fifth of the training episodes from another scene (every number shifted, as a camera
    moved and a darker room shift the silhouette numbers): fresh episodes of that scene are
    not novel (the threshold covers 1.5 x the 95th percentile out of fold), with the median rule
    alone they were; episodes unlike both scenes still are, and a one-scene fit's threshold is
    the median rule's."""
    rng = np.random.default_rng(4)
    main, y_main = _sequences(rng, 24, signal=2.0)
    other, y_other = _sequences(rng, 6, signal=2.0)
    shift = lambda seqs, by: [s + by for s in seqs]   # noqa: E731
    seqs, y = main + shift(other, 3.0), np.r_[y_main, y_other]
    fresh, _ = _sequences(rng, 20, signal=2.0)
    r = TimeReadout(n_actions=2).fit(seqs, y)
    assert _novel_share(r, shift(fresh, 3.0)) <= 0.1
    assert _novel_share(r, shift(fresh, 9.0)) == 1.0
    assert _novel_share(r, fresh) <= 0.1
    import flexstate.methods.flex.readout as readout
    monkeypatch.setattr(readout, "NOVELTY_Q_MARGIN", 0.0)      # the median rule alone
    r0 = TimeReadout(n_actions=2).fit(seqs, y)
    assert _novel_share(r0, shift(fresh, 3.0)) >= 0.5
    one = TimeReadout(n_actions=2).fit(main, y_main)
    monkeypatch.setattr(readout, "NOVELTY_Q_MARGIN", 1.5)
    assert np.array_equal(TimeReadout(n_actions=2).fit(main, y_main).novelty_threshold_, one.novelty_threshold_)
