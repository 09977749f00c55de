"""The forward algorithm against hmmlearn, a hand-worked example, and its edge cases."""

import numpy as np
import pytest
from hmmlearn.hmm import GaussianHMM

from flexstate.methods.paper.hmm import (
    ForwardFilter,
    forward_log,
    sample_states,
    start_distribution,
    transition_counts,
    transition_matrix,
)
from flexstate.methods.paper.states import gaussian_log_density, precision_cholesky


def _random_model(rng, R, Q):
    T = rng.random((R, R)) + 0.05
    T /= T.sum(1, keepdims=True)
    start = rng.random(R) + 0.1
    start /= start.sum()
    means = rng.normal(scale=2.0, size=(R, Q))
    A = rng.normal(size=(R, Q, Q))
    covs = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(Q)
    return start, T, means, covs


@pytest.mark.parametrize("seed", range(6))
def test_forward_equals_hmmlearn_score(seed):
    rng = np.random.default_rng(seed)
    R, Q, n = int(rng.integers(2, 14)), int(rng.integers(1, 6)), int(rng.integers(5, 300))
    start, T, means, covs = _random_model(rng, R, Q)
    ref = GaussianHMM(n_components=R, covariance_type="full", init_params="", params="")
    ref.startprob_, ref.transmat_, ref.means_, ref.covars_ = start, T, means, covs
    X, _ = ref.sample(n, random_state=seed)
    log_em = gaussian_log_density(X, means, precision_cholesky(covs))
    expected = ref.score(X)
    ll_log, _ = forward_log(start, T, log_em)
    ll_filter = ForwardFilter(start[None], T[None]).trace(log_em)[-1, 0]
    assert ll_log == pytest.approx(expected, rel=1e-9)
    assert ll_filter == pytest.approx(expected, rel=1e-9)


def test_stepping_equals_batch_for_all_actions():
    rng = np.random.default_rng(7)
    A, R, n = 3, 9, 150
    T = rng.random((A, R, R))
    T /= T.sum(-1, keepdims=True)
    start = np.full((A, R), 1 / R)
    log_em = rng.normal(scale=4, size=(n, R))
    missing = rng.random(n) < 0.1
    f = ForwardFilter(start, T)
    stepped = np.array([f.step(None if missing[t] else log_em[t]).log_likelihood for t in range(n)])
    assert np.array_equal(stepped, f.trace(log_em, missing))
    ref = np.array([forward_log(start[a], T[a], np.where(missing[:, None], 0.0, log_em))[0]
                    for a in range(A)])
    assert np.allclose(stepped[-1], ref, rtol=1e-10)


def test_hand_worked_two_state_example():
    # Rabiner-style example worked by hand:
    # q = (0.6, 0.4), T = [[0.7, 0.3], [0.4, 0.6]], emissions b(x1) = (0.5, 0.1), b(x2) = (0.4, 0.3).
    # alpha1 = (0.6*0.5, 0.4*0.1) = (0.30, 0.04)
    # alpha2_1 = (0.30*0.7 + 0.04*0.4) * 0.4 = 0.226 * 0.4 = 0.0904
    # alpha2_2 = (0.30*0.3 + 0.04*0.6) * 0.3 = 0.114 * 0.3 = 0.0342
    # P(x1, x2) = 0.1246
    f = ForwardFilter(np.array([[0.6, 0.4]]), np.array([[[0.7, 0.3], [0.4, 0.6]]]))
    s1 = f.step(np.log([0.5, 0.1]))
    assert np.exp(s1.log_likelihood[0]) == pytest.approx(0.34)
    s2 = f.step(np.log([0.4, 0.3]))
    assert np.exp(s2.log_likelihood[0]) == pytest.approx(0.1246)
    assert s2.state_posterior == pytest.approx([0.0904 / 0.1246, 0.0342 / 0.1246])
    assert s2.map_state == 0


def test_missing_frame_advances_by_transition_only():
    T = np.array([[[0.0, 1.0], [1.0, 0.0]]])  # deterministic flip
    f = ForwardFilter(np.array([[1.0, 0.0]]), T)
    f.step(np.log([0.5, 0.5]))
    s = f.step(None)
    assert s.state_posterior == pytest.approx([0.0, 1.0])
    assert s.log_likelihood[0] == pytest.approx(np.log(0.5))


def test_zero_counts_give_no_nan_and_minus_inf_paths():
    # Pure counts: state 1 never left in action 0 -> a uniform row; 0->1 never seen in action 1.
    states_a = [np.array([0, 0, 0, 1, 1])]
    states_b = [np.array([1, 1, 0, 0])]
    counts = np.stack([transition_counts(states_a, 3), transition_counts(states_b, 3)])
    T = transition_matrix(counts, 0.0)
    assert not np.isnan(T).any()
    assert np.allclose(T.sum(-1), 1.0)
    assert np.allclose(T[0, 2], 1 / 3)           # state 2 never seen: no preference
    f = ForwardFilter(np.full((2, 3), 1 / 3), T)
    big = np.array([0.0, -np.inf, -np.inf])      # surely state 0
    then1 = np.array([-50.0, 0.0, -50.0])        # clearly state 1
    f.step(big)
    s = f.step(np.array([-np.inf, 0.0, -np.inf]))  # must be state 1: 0->1 impossible for action 1
    assert np.isfinite(s.log_likelihood[0]) and s.log_likelihood[1] == -np.inf
    assert s.posterior == pytest.approx([1.0, 0.0])
    s = f.step(then1)
    assert not np.isnan(s.posterior).any() and not np.isnan(s.state_posterior).any()
    # Every action impossible: uniform action posterior, still no NaN.
    f.reset()
    s = f.step(np.full(3, -np.inf))
    assert s.posterior == pytest.approx([0.5, 0.5]) and not np.isnan(s.state_posterior).any()


def test_no_underflow_on_ten_thousand_frames():
    rng = np.random.default_rng(3)
    R = 13
    T = rng.random((2, R, R))
    T /= T.sum(-1, keepdims=True)
    log_em = rng.normal(loc=-30, scale=5, size=(10_000, R))   # tiny emissions: linear space underflows
    f = ForwardFilter(np.full((2, R), 1 / R), T)
    ll = f.trace(log_em)[-1]
    assert np.all(np.isfinite(ll)) and ll[0] < -200_000
    assert ll[0] == pytest.approx(forward_log(np.full(R, 1 / R), T[0], log_em)[0], rel=1e-9)


def test_learned_prior_counts_first_states():
    p = start_distribution([np.array([-1, 2, 1]), np.array([2, 0])], 3, learned=True)
    assert p == pytest.approx([0, 0, 1])
    assert start_distribution([], 4, learned=False) == pytest.approx([0.25] * 4)


def test_sampled_state_sequences_follow_the_transitions():
    T = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.5, 0.0, 0.5]])
    s = sample_states(np.array([1.0, 0, 0]), T, 20_000, np.random.default_rng(0))
    assert s[0] == 0
    emp = transition_matrix(transition_counts([s], 3))
    assert np.allclose(emp, T, atol=0.02)
    assert emp[0, 2] == 0 and emp[1, 0] == 0     # impossible transitions never sampled
