"""The state space (METHOD.md steps 6-7): PCA of shapeme histograms to Q dimensions, an
R-component full-covariance GMM over it, and the emission log-likelihoods of the HMMs.

scikit-learn fits; the hot path (``log_emission``) is plain numpy on stored arrays, so it
runs on a loaded model without scikit-learn's per-call validation.
"""

from __future__ import annotations

import numpy as np
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture

from flexstate.errors import NotFittedError

__all__ = ["StateSpace", "gaussian_log_density", "precision_cholesky"]

_LOG_2PI = float(np.log(2 * np.pi))


def precision_cholesky(covariances: np.ndarray) -> np.ndarray:
    """(R, Q, Q) covariances -> (R, Q, Q) upper factors U with U U^T = Sigma^-1."""
    R, Q, _ = covariances.shape
    out = np.empty_like(covariances, dtype=np.float64)
    eye = np.eye(Q)
    for i in range(R):
        L = np.linalg.cholesky(covariances[i])
        out[i] = np.linalg.solve(L, eye).T
    return out


def gaussian_log_density(X: np.ndarray, means: np.ndarray, prec_chol: np.ndarray) -> np.ndarray:
    """log N(x | mu_i, Sigma_i) for (N, Q) points and R components -> (N, R)."""
    X = np.asarray(X, dtype=np.float64)
    Q = X.shape[1]
    log_det = np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(axis=1)  # (R,)
    # y[n, i] = (x_n - mu_i) U_i  ==  x_n U_i - mu_i U_i
    y = np.einsum("nq,iqp->nip", X, prec_chol) - np.einsum("iq,iqp->ip", means, prec_chol)[None]
    return -0.5 * (Q * _LOG_2PI + (y * y).sum(axis=2)) + log_det


class StateSpace:
    """PCA (Q components) + GMM (R states, full covariances) over shapeme histograms.

    Attributes
    ----------
    pca_mean_ : ndarray of shape (K,)
    pca_components_ : ndarray of shape (Q, K)
    weights_ : ndarray of shape (R,)
    means_ : ndarray of shape (R, Q)
    covariances_ : ndarray of shape (R, Q, Q)
    """

    def __init__(self, *, n_components: int = 5, n_states: int = 13, reg_covar: float = 1e-6,
                 n_init: int = 1, seed: int = 0) -> None:
        self.n_components = n_components
        self.n_states = n_states
        self.reg_covar = reg_covar
        self.n_init = n_init
        self.seed = seed

    def fit(self, SH: np.ndarray) -> StateSpace:
        """SH : ndarray of shape (N, K), shapeme histograms of all training frames."""
        SH = np.asarray(SH, dtype=np.float64)
        if len(SH) < max(self.n_states, self.n_components + 1):
            raise ValueError(f"need more training frames than n_states={self.n_states} "
                             f"and n_components={self.n_components}, got {len(SH)}")
        pca = PCA(n_components=self.n_components, random_state=self.seed).fit(SH)
        gmm = GaussianMixture(n_components=self.n_states, covariance_type="full",
                              reg_covar=self.reg_covar, n_init=self.n_init,
                              random_state=self.seed).fit(pca.transform(SH))
        return self.set_params_from_arrays(pca.mean_, pca.components_, gmm.weights_,
                                           gmm.means_, gmm.covariances_)

    def set_params_from_arrays(self, pca_mean, pca_components, weights, means,
                               covariances) -> StateSpace:
        self.pca_mean_ = np.asarray(pca_mean, dtype=np.float64)
        self.pca_components_ = np.asarray(pca_components, dtype=np.float64)
        self.weights_ = np.asarray(weights, dtype=np.float64)
        self.means_ = np.asarray(means, dtype=np.float64)
        self.covariances_ = np.asarray(covariances, dtype=np.float64)
        self.n_components, self.n_states = self.pca_components_.shape[0], len(self.weights_)
        self._prec_chol = precision_cholesky(self.covariances_)
        with np.errstate(divide="ignore"):
            self._log_weights = np.log(self.weights_)
        return self

    def _check(self) -> None:
        if not hasattr(self, "means_"):
            raise NotFittedError("StateSpace is not fitted; call fit() first")

    def transform(self, SH: np.ndarray) -> np.ndarray:
        """(N, K) shapeme histograms -> (N, Q) PCA coordinates."""
        self._check()
        return (np.asarray(SH, dtype=np.float64) - self.pca_mean_) @ self.pca_components_.T

    def log_emission(self, SH: np.ndarray, *, include_weights: bool = True) -> np.ndarray:
        """(N, K) -> (N, R): log O_i(x) = log pi_i + log N(x | mu_i, Sigma_i) (paper), or
        without log pi_i when ``include_weights`` is False (a plain Gaussian HMM)."""
        return self.log_emission_pca(self.transform(SH), include_weights=include_weights)

    def log_emission_pca(self, X: np.ndarray, *, include_weights: bool = True) -> np.ndarray:
        self._check()
        out = gaussian_log_density(X, self.means_, self._prec_chol)
        if include_weights:
            out += self._log_weights
        return out

    def predict(self, SH: np.ndarray) -> np.ndarray:
        """Hard state of each frame: argmax_i pi_i N(x | mu_i, Sigma_i); (N,) int."""
        return self.log_emission(SH, include_weights=True).argmax(axis=1)

    def sample_emissions(self, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One PCA-space point per state in ``states``: x ~ N(mu_s, Sigma_s); (T, Q)."""
        self._check()
        states = np.asarray(states, dtype=np.int64)
        L = np.linalg.cholesky(self.covariances_)[states]        # (T, Q, Q)
        z = rng.standard_normal((len(states), self.n_components))
        return self.means_[states] + np.einsum("tqp,tp->tq", L, z)
