"""Every fast path against the plain reference next to it: bit for bit where the fast path
promises it, within the stated tolerance where it reorders floating-point arithmetic.

Each test runs on the numpy backend and, when numba is installed (``flexstate[fast]``), on
the compiled kernels too. No timing here: speed lives in ``bench/run.py``.
"""

import numpy as np
import pytest

from flexstate import accel
from flexstate.config import FeatureConfig
from flexstate.methods.paper.features import (
    _angle_bins,
    _mean_distance,
    _tables,
    canny_threshold,
    edge_indices,
    edge_map,
    frame_edge_indices,
    frame_features,
    frame_features_reference,
    radial_edges,
    ring_thresholds,
    shape_contexts,
    shape_contexts_fast,
)
from synth import cloth_frames

CFG = FeatureConfig()


@pytest.fixture(params=["numpy", "numba"])
def backend(request):
    if request.param == "numba" and not accel.numba_available():
        pytest.skip("numba not installed (the optional 'fast' extra)")
    previous = accel.set_backend(request.param)
    yield request.param
    accel.set_backend(previous)


# -- edges ------------------------------------------------------------------------------------
@pytest.mark.parametrize("blur", [0, 3, 5, 7])
@pytest.mark.parametrize("high", [10.0, 100.0, 100.5, 300.0])
def test_frame_edge_indices_equals_opencv_canny(backend, blur, high):
    """The compiled suppression + list against cv2.Canny + flatnonzero, on cloth-like frames,
    noise (every gradient direction, ties) and tiny frames (borders everywhere)."""
    rng = np.random.default_rng(int(high) + blur)
    frames = list(cloth_frames(6, 96, seed=blur)) + [
        rng.integers(0, 256, (int(rng.integers(1, 40)), int(rng.integers(1, 50)))).astype(np.uint8)
        for _ in range(40)]
    frames += [np.zeros((16, 16), np.uint8), np.tile(np.arange(0, 256, 8, dtype=np.uint8), (8, 1))]
    frames += [np.kron(rng.integers(0, 2, (8, 9)), np.ones((5, 5), np.int64)).astype(np.uint8) * 255
               for _ in range(4)]                      # steps strong enough for any threshold
    cfg = FeatureConfig(blur_ksize=blur, canny_high=high, canny_low=high / 2)
    n_edges = 0
    for f in frames:
        ref = edge_indices(edge_map(f, cfg))
        got = frame_edge_indices(f, cfg)
        np.testing.assert_array_equal(got, ref)
        n_edges += len(ref)
    assert n_edges > 100  # the frames do have edges to get wrong


def test_canny_threshold_is_what_opencv_compares():
    """A vertical step of height h gives Sobel dx = 4h; squared, 16 h^2: just above and just
    below the threshold decide edge / no edge, in cv2.Canny and in canny_threshold alike."""
    img = np.zeros((9, 9), np.uint8)
    img[:, 5:] = 25                      # |dx| = 100 at the step, |dy| = 0
    for t in (99.9, 100.0, 100.01):
        cfg = FeatureConfig(blur_ksize=0, canny_high=t, canny_low=t)
        opencv_has_edges = bool(edge_map(img, cfg).any())
        assert opencv_has_edges == (100 * 100 > canny_threshold(cfg))
    assert canny_threshold(FeatureConfig(canny_high=100.5)) == 10100


# -- shape contexts --------------------------------------------------------------------------
@pytest.mark.parametrize("extent", [2, 9, 64, 256, 1000])
def test_shape_contexts_fast_equals_reference_on_pixel_grid(backend, extent):
    rng = np.random.default_rng(extent)
    for M in (2, 3, 17, 128):
        pts = rng.integers(0, extent, size=(4, M, 2)).astype(np.float32)
        ref = shape_contexts(pts, CFG)
        assert np.array_equal(shape_contexts_fast(pts, CFG), ref)
        assert np.array_equal(shape_contexts_fast(pts[1], CFG), ref[1])    # unbatched


def test_shape_contexts_fast_degenerate_sets(backend):
    same = np.full((1, 10, 2), 7.0, np.float32)                 # all points equal: mean 1, r = 0
    assert np.array_equal(shape_contexts_fast(same, CFG), shape_contexts(same, CFG))
    assert shape_contexts(same, CFG)[0, 0].sum() == 9          # every other point in ring 0
    dup = np.array([[[0, 0], [0, 0], [5, 0], [0, 200]]], np.float32)  # duplicates, far outlier
    assert np.array_equal(shape_contexts_fast(dup, CFG), shape_contexts(dup, CFG))


@pytest.mark.parametrize("cfg", [FeatureConfig(n_r=5, n_theta=12), FeatureConfig(n_r=12, n_theta=24),
                                 FeatureConfig(n_theta=1, r_inner=0.01, r_outer=8.0)])
def test_shape_contexts_fast_other_bin_layouts(backend, cfg):
    pts = np.random.default_rng(3).integers(0, 300, size=(3, 50, 2)).astype(np.float32)
    assert np.array_equal(shape_contexts_fast(pts, cfg), shape_contexts(pts, cfg))


def test_off_grid_points_fall_back_to_the_reference(backend):
    pts = np.random.default_rng(4).random((2, 30, 2)).astype(np.float32) * 100   # not integers
    assert np.array_equal(shape_contexts_fast(pts, CFG), shape_contexts(pts, CFG))
    big = np.random.default_rng(5).integers(0, 3000, size=(1, 30, 2)).astype(np.float32)
    assert np.array_equal(shape_contexts_fast(big, CFG), shape_contexts(big, CFG))


def test_angle_table_is_the_reference_arithmetic_on_every_vector():
    # Exhaustive over |dx|, |dy| < 256, evaluated in a shuffled layout (a different array
    # shape and order than the table was built in).
    tab = _tables(256, CFG.n_theta)
    r = np.arange(-255, 256, dtype=np.float32)
    dy, dx = (a.ravel() for a in np.meshgrid(r, r, indexing="ij"))
    perm = np.random.default_rng(0).permutation(len(dx))
    direct = np.empty(len(dx), np.int64)
    direct[perm] = _angle_bins(dx[perm], dy[perm], CFG.n_theta)
    assert np.array_equal(tab.theta_bin, direct)
    assert np.array_equal(tab.dist, np.sqrt(dx * dx + dy * dy))
    # Reading backwards gives the opposite vector's bin (as p_i - p_j: zeros are +0, not -0).
    zero = np.float32(0.0)
    assert np.array_equal(tab.theta_bin_rev, _angle_bins(zero - dx, zero - dy, CFG.n_theta))


def test_ring_thresholds_split_distances_exactly_like_the_division():
    edges = radial_edges(CFG).astype(np.float32)
    rng = np.random.default_rng(6)
    means = np.concatenate([rng.uniform(1, 400, 200), [1.0, 3.0, 0.1]]).astype(np.float32)
    thr = ring_thresholds(means, CFG)
    for b, m in enumerate(means):
        for k, e in enumerate(edges):
            t = thr[b, k]
            # every float32 within 64 ulps of the threshold, on both sides
            bits = np.arange(-64, 65, dtype=np.int32) + t.view(np.int32)
            d = bits.view(np.float32)
            assert np.array_equal(d / m >= e, d >= t)


def test_mean_distance_does_not_depend_on_summation_order():
    rng = np.random.default_rng(7)
    pts = rng.integers(0, 512, size=(128, 2)).astype(np.float32)
    dv = pts[None] - pts[:, None]
    dist = np.sqrt((dv * dv).sum(-1))
    exact = np.float32(sum(sorted(map(float, dist.ravel()))) / (128 * 127))
    assert _mean_distance(dist[None])[0] == exact
    assert _mean_distance(dist[rng.permutation(128)][None])[0] == exact


# -- frame features -------------------------------------------------------------------------
@pytest.mark.parametrize("size", [96, 256, 512])
def test_frame_features_equal_reference_and_draw_the_same_numbers(backend, size):
    frames = cloth_frames(6, size, seed=size)
    frames[2] = 0                                    # a missing frame in the middle
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    desc, missing = frame_features(frames, CFG, rng_a)
    ref_desc, ref_missing = frame_features_reference(frames, CFG, rng_b)
    assert missing.tolist() == ref_missing.tolist() and missing[2] and missing.sum() == 1
    assert np.array_equal(desc, ref_desc)
    assert rng_a.integers(1 << 30) == rng_b.integers(1 << 30)


def test_frame_features_non_square_frames(backend):
    frames = cloth_frames(3, 256, seed=9)[:, 40:200, :]
    a = frame_features(frames, CFG, np.random.default_rng(2))
    b = frame_features_reference(frames, CFG, np.random.default_rng(2))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# -- shapemes --------------------------------------------------------------------------------
def test_nearest_shapeme_equals_reference_ties_included():
    from flexstate.methods.paper.shapemes import nearest_shapeme, nearest_shapeme_reference

    rng = np.random.default_rng(10)
    # Descriptors like the real ones: small integer counts / (M - 1).
    x = (rng.poisson(0.6, size=(5000, 60)) / np.float32(127)).astype(np.float32)
    c = (rng.poisson(0.6, size=(32, 60)) / np.float32(127)).astype(np.float32)
    c[7] = c[3]                       # an exact tie: both must answer the first, 3
    x[:50] = c[3]
    got, ref = nearest_shapeme(x, c), nearest_shapeme_reference(x, c)
    assert np.array_equal(got, ref)
    assert (got[:50] == 3).all() and (got != 7).all()


# -- state space ------------------------------------------------------------------------------
def test_gaussian_log_density_matches_reference():
    from flexstate.methods.paper.states import (
        gaussian_log_density,
        gaussian_log_density_reference,
        precision_cholesky,
    )

    rng = np.random.default_rng(11)
    for Q, R in ((1, 1), (3, 4), (5, 13), (9, 13)):
        means = rng.normal(size=(R, Q))
        Af = rng.normal(size=(R, Q, Q))
        covs = Af @ Af.transpose(0, 2, 1) * 0.05 + 1e-3 * np.eye(Q)
        pc = precision_cholesky(covs)
        X = rng.normal(size=(200, Q))
        ref = gaussian_log_density_reference(X, means, pc)
        assert np.allclose(gaussian_log_density(X, means, pc), ref, rtol=1e-10, atol=1e-8)


def test_state_space_log_emission_matches_reference():
    from flexstate.methods.paper.states import StateSpace

    rng = np.random.default_rng(12)
    x = rng.gamma(1.0, size=(600, 32)) * (1 + np.arange(32))
    sh = x / x.sum(1, keepdims=True)
    ss = StateSpace(n_components=5, n_states=13, seed=0).fit(sh)
    for w in (True, False):
        ref = ss.log_emission_reference(sh, include_weights=w)
        assert np.allclose(ss.log_emission(sh, include_weights=w), ref, rtol=1e-10, atol=1e-8)
        assert np.allclose(ss.log_emission(sh[:1], include_weights=w), ref[:1], rtol=1e-10, atol=1e-8)
        pca_ref = ss.log_emission_reference(sh, include_weights=w)
        assert np.allclose(ss.log_emission_pca(ss.transform(sh), include_weights=w), pca_ref,
                           rtol=1e-10, atol=1e-8)
    assert np.array_equal(ss.predict(sh), ss.log_emission_reference(sh).argmax(1))
    # A state with zero weight is impossible under the paper's emissions, never NaN.
    ss.set_params_from_arrays(ss.pca_mean_, ss.pca_components_,
                              np.r_[0.0, ss.weights_[1:] / ss.weights_[1:].sum()],
                              ss.means_, ss.covariances_)
    le = ss.log_emission(sh)
    assert (le[:, 0] == -np.inf).all() and np.isfinite(le[:, 1:]).all()


# -- forward filter --------------------------------------------------------------------------
def _model(rng, A, R, pseudo=0.1, zeros=False):
    counts = rng.poisson(2.0, size=(A, R, R)).astype(float)
    if zeros:
        counts[:, :, ::3] = 0.0
    from flexstate.methods.paper.hmm import transition_matrix

    return np.full((A, R), 1.0 / R), transition_matrix(counts, pseudo)


@pytest.mark.parametrize("spread", [8.0, 3000.0])
@pytest.mark.parametrize("T", [1, 2, 3, 4, 5, 43, 128, 1000])
def test_trace_equals_forward_log(backend, T, spread):
    # spread 3000: per-frame log emissions thousands of nats apart, like a fitted GMM's.
    from flexstate.methods.paper.hmm import ForwardFilter, forward_log

    rng = np.random.default_rng(T)
    start, trans = _model(rng, 2, 13)
    le = rng.normal(-30, spread, size=(T, 13))
    missing = rng.random(T) < 0.1
    f = ForwardFilter(start, trans)
    trace = f.trace(le, missing)[-1]
    ref = np.array([forward_log(start[a], trans[a], np.where(missing[:, None], 0.0, le))[0]
                    for a in range(2)])
    assert np.allclose(trace, ref, rtol=1e-12, atol=0)
    assert f.n_steps == T and np.array_equal(f.log_likelihood, trace)   # trace left it stepped


def test_long_tiny_emissions_and_zero_probability_paths(backend):
    from flexstate.methods.paper.hmm import ForwardFilter, forward_log

    rng = np.random.default_rng(20)
    start, trans = _model(rng, 3, 9, pseudo=0.0, zeros=True)   # pure counts: impossible moves
    le = rng.normal(-300, 40, size=(10_000, 9))                 # linear space would underflow
    f = ForwardFilter(start, trans)
    ll = f.trace(le)[-1]
    ref = np.array([forward_log(start[a], trans[a], le)[0] for a in range(3)])
    assert np.allclose(ll, ref, rtol=1e-11)
    assert np.array_equal(np.isneginf(ll), np.isneginf(ref))
    # A frame only state 1 can explain, after one only state 0 can: 0 -> 1 is impossible
    # wherever trans[a, 0, 1] == 0.
    le2 = np.full((2, 9), -np.inf)
    le2[0, 0] = 0.0
    le2[1, 1] = 0.0
    s = f.trace(le2)[-1]
    assert np.array_equal(np.isneginf(s), trans[:, 0, 1] == 0) and not np.isnan(s).any()
    bad = le[:5].copy()
    bad[2] = -np.inf                                            # no state explains frame 2
    assert (f.trace(bad)[-1] == -np.inf).all()


def test_stepping_equals_trace_and_log_space_posteriors(backend):
    from flexstate.methods.paper.hmm import ForwardFilter, forward_log, logsumexp

    rng = np.random.default_rng(21)
    start, trans = _model(rng, 2, 13)
    le = rng.normal(-20, 6, size=(300, 13))
    missing = rng.random(300) < 0.1
    f = ForwardFilter(start, trans)
    steps = [f.step(None if missing[t] else le[t]) for t in range(300)]
    assert np.array_equal(np.array([s.log_likelihood for s in steps]), f.trace(le, missing))
    em = np.where(missing[:, None], 0.0, le)
    ll, la = zip(*(forward_log(start[a], trans[a], em) for a in range(2)), strict=True)
    la = np.stack(la)                                   # (A, T, R) log alpha
    lik = logsumexp(la, axis=2)                         # (A, T)
    post = np.exp(lik - logsumexp(lik, axis=0))         # P(a | x_1..x_t)
    state = np.einsum("at,atr->tr", post, np.exp(la - lik[..., None]))
    for t in (0, 1, 150, 299):
        assert np.allclose(steps[t].log_likelihood, lik[:, t], rtol=1e-12)
        assert np.allclose(steps[t].posterior, post[:, t], rtol=1e-9, atol=1e-12)
        assert np.allclose(steps[t].state_posterior, state[t], rtol=1e-9, atol=1e-12)
        assert steps[t].map_state == int(np.argmax(state[t]))


def test_numba_step_agrees_with_numpy_step():
    if not accel.numba_available():
        pytest.skip("numba not installed (the optional 'fast' extra)")
    from flexstate.methods.paper.hmm import ForwardFilter

    rng = np.random.default_rng(22)
    start, trans = _model(rng, 2, 13)
    le = rng.normal(-20, 6, size=(200, 13))
    le[50] = -np.inf                                   # every action dies here
    runs = {}
    for name in ("numpy", "numba"):
        previous = accel.set_backend(name)
        try:
            f = ForwardFilter(start, trans)
            runs[name] = [f.step(le[t] if t % 7 else None) for t in range(200)]
        finally:
            accel.set_backend(previous)
    for a, b in zip(runs["numpy"], runs["numba"], strict=True):
        assert np.allclose(a.log_likelihood, b.log_likelihood, rtol=1e-12)
        assert np.allclose(a.posterior, b.posterior, rtol=1e-10, atol=1e-14)
        assert np.allclose(a.state_posterior, b.state_posterior, rtol=1e-10, atol=1e-14)
        assert a.map_state == b.map_state
