"""Shapemes and the state space against scikit-learn's own predict paths."""

import numpy as np
import pytest
from scipy.special import logsumexp
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture

from flexstate.methods.paper.shapemes import ShapemeCodebook, nearest_shapeme, shapeme_histograms
from flexstate.methods.paper.states import StateSpace


def _sh(rng, n=400, K=16):
    x = rng.gamma(1.0, size=(n, K)) * (1 + np.arange(K))
    return x / x.sum(1, keepdims=True)


def test_state_space_matches_sklearn():
    rng = np.random.default_rng(0)
    X = _sh(rng)
    ss = StateSpace(n_components=4, n_states=5, seed=3).fit(X)
    pca = PCA(4, random_state=3).fit(X)
    gmm = GaussianMixture(5, covariance_type="full", random_state=3).fit(pca.transform(X))
    Z = pca.transform(X)
    assert np.allclose(ss.transform(X), Z)
    assert np.allclose(logsumexp(ss.log_emission(X), axis=1), gmm.score_samples(Z), rtol=1e-10)
    assert np.array_equal(ss.predict(X), gmm.predict(Z))
    # Without the weights: plain Gaussian log densities.
    assert np.allclose(ss.log_emission(X, include_weights=False) + np.log(gmm.weights_),
                       gmm._estimate_weighted_log_prob(Z))


def test_sampled_emissions_have_the_state_moments():
    rng = np.random.default_rng(1)
    ss = StateSpace(n_components=2, n_states=3).fit(_sh(rng))
    x = ss.sample_emissions(np.full(20_000, 2), np.random.default_rng(0))
    assert np.allclose(x.mean(0), ss.means_[2], atol=0.01 * np.abs(ss.means_).max() + 1e-3)
    assert np.allclose(np.cov(x.T), ss.covariances_[2], rtol=0.1, atol=1e-6)


def test_shapeme_histograms_nearest_and_normalised():
    rng = np.random.default_rng(2)
    desc = rng.random((3, 50, 60)).astype(np.float32)
    cb = ShapemeCodebook(n_shapemes=8, seed=0).fit(desc.reshape(-1, 60))
    sh = cb.histograms(desc)
    assert sh.shape == (3, 8) and np.allclose(sh.sum(1), 1.0)
    brute = np.argmin(((desc.reshape(-1, 1, 60) - cb.shapemes_[None]) ** 2).sum(-1), axis=1)
    assert np.array_equal(nearest_shapeme(desc.reshape(-1, 60), cb.shapemes_), brute)
    assert np.allclose(sh[0], np.bincount(brute[:50], minlength=8) / 50)
    assert np.array_equal(shapeme_histograms(desc, cb.shapemes_), sh)


def test_full_kmeans_option_and_too_few_samples():
    rng = np.random.default_rng(4)
    X = rng.random((100, 6)).astype(np.float32)
    assert ShapemeCodebook(n_shapemes=4, kmeans="full").fit(X).shapemes_.shape == (4, 6)
    with pytest.raises(ValueError, match="n_shapemes"):
        ShapemeCodebook(n_shapemes=200).fit(X)
