"""The state space (docs/method.md, steps 6-7): PCA of shapeme histograms to Q dimensions, an
R-component full-covariance GMM over it, and the emission log-likelihoods of the HMMs.

scikit-learn fits; the hot path (``log_emission``) is plain numpy on stored arrays, so it
runs on a loaded model without scikit-learn's per-call validation. It is two matrix
products: the PCA projection, then all R densities at once as quadratic forms over
``(x_p x_q, x_p)`` features, instead of one whitening ``einsum`` per term.
``gaussian_log_density_reference`` keeps the plain formula; the two agree to ~1e-12
relative (tested).
"""

from __future__ import annotations

import numpy as np
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from flexstate.errors import NotFittedError

__all__ = ["StateSpace", "gaussian_log_density", "gaussian_log_density_reference",
           "precision_cholesky"]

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
    return _QuadraticForms(means, prec_chol)(np.asarray(X, dtype=np.float64))


class _QuadraticForms:
    """All R Gaussian log densities as one matrix product over quadratic features.

    log N_i(x) = c_i + x . l_i - 1/2 x' L_i x with L_i = U_i U_i' = Sigma_i^-1, l_i = L_i mu_i;
    with phi(x) = (x_p x_q for p <= q, x_p) that is ``phi(x) @ W + c``: one (N, Q(Q+3)/2) x
    (Q(Q+3)/2, R) product instead of R whitening products. Expanding the square costs a
    little precision where |mu_i| is large against the spread of component i; in PCA space
    (centred data) it agrees with the reference to ~1e-12 relative (tested).
    """

    def __init__(self, means: np.ndarray, prec_chol: np.ndarray) -> None:
        means = np.asarray(means, dtype=np.float64)
        U = np.asarray(prec_chol, dtype=np.float64)
        R, Q = means.shape
        L = U @ U.transpose(0, 2, 1)
        iu0, iu1 = np.triu_indices(Q)
        quad = np.where(iu0 == iu1, -0.5, -1.0)[None, :] * L[:, iu0, iu1]     # (R, P)
        lin = np.einsum("ipq,iq->ip", L, means)                               # (R, Q)
        log_det = np.log(np.diagonal(U, axis1=1, axis2=2)).sum(axis=1)
        self._iu = (iu0, iu1)
        self.W = np.ascontiguousarray(np.concatenate([quad, lin], axis=1).T)  # (P + Q, R)
        self.const = log_det - 0.5 * Q * _LOG_2PI - 0.5 * np.einsum("ip,ip->i", means, lin)

    def features(self, X: np.ndarray) -> np.ndarray:
        """phi(x) as (P + Q, N): built by rows, which are long and contiguous (by columns,
        each numpy call would loop over N short rows)."""
        iu0, iu1 = self._iu
        P = len(iu0)
        XT = np.ascontiguousarray(X.T)
        phi = np.empty((len(self.W), len(X)))
        np.multiply(XT[iu0], XT[iu1], out=phi[:P])
        phi[P:] = XT
        return phi

    def __call__(self, X: np.ndarray, const: np.ndarray | None = None) -> np.ndarray:
        out = self.features(X).T @ self.W
        out += self.const if const is None else const
        return out


def gaussian_log_density_reference(X: np.ndarray, means: np.ndarray,
                                   prec_chol: np.ndarray) -> np.ndarray:
    """The plain formula of ``gaussian_log_density``, one ``einsum`` per term."""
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
        # One thread: these are 5x5 solves, and a multi-threaded BLAS waking workers for each
        # costs far more than the solve (docs/performance.md, *Small costs behind choices in the code*).
        with threadpool_limits(1):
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
        self._quad = _QuadraticForms(self.means_, self._prec_chol)
        self._const_w = self._quad.const + self._log_weights
        self._proj = np.ascontiguousarray(self.pca_components_.T)      # (K, Q)
        self._proj_mean = self.pca_mean_ @ self._proj                   # (Q,)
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
        without log pi_i when ``include_weights`` is False (a plain Gaussian HMM).

        Equals ``log_emission_reference`` to ~1e-12 relative (tested)."""
        self._check()
        X = np.asarray(SH, dtype=np.float64) @ self._proj
        X -= self._proj_mean
        return self._quad(X, self._const_w if include_weights else None)

    def log_emission_reference(self, SH: np.ndarray, *, include_weights: bool = True
                               ) -> np.ndarray:
        """The plain path of ``log_emission``: PCA, then the reference densities."""
        self._check()
        out = gaussian_log_density_reference(self.transform(SH), self.means_, self._prec_chol)
        if include_weights:
            out += self._log_weights
        return out

    def log_emission_pca(self, X: np.ndarray, *, include_weights: bool = True) -> np.ndarray:
        """(N, Q) PCA coordinates -> (N, R), as ``log_emission``."""
        self._check()
        return self._quad(np.asarray(X, dtype=np.float64),
                          self._const_w if include_weights else None)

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
