"""Shapemes (docs/method.md, steps 4-5): a k-means codebook over shape contexts, and per-frame
shapeme histograms SH (counts of key points per nearest shapeme, divided by M)."""

from __future__ import annotations

import numpy as np
from sklearn.cluster import KMeans, MiniBatchKMeans
from threadpoolctl import threadpool_limits

from flexstate.errors import NotFittedError

__all__ = ["ShapemeCodebook", "nearest_shapeme", "nearest_shapeme_reference",
           "shapeme_histograms"]


def nearest_shapeme(descriptors: np.ndarray, shapemes: np.ndarray) -> np.ndarray:
    """Index of the nearest shapeme (squared Euclidean) for each row of ``(N, D)``.

    argmax of ``x.c - |c|^2 / 2``: one pass fewer than the reference's ``|c|^2 - 2 x.c``,
    and bit-for-bit the same answer, ties included: scaling by -2 is exact in floating
    point, so ``fl(|c|^2 - 2 s) = -2 fl(s - |c|^2 / 2)`` for the same product ``s``.
    """
    x = np.asarray(descriptors, dtype=np.float32)
    c = np.asarray(shapemes, dtype=np.float32)
    scores = x @ c.T
    scores -= np.float32(0.5) * (c * c).sum(axis=1)
    return scores.argmax(axis=1)


def nearest_shapeme_reference(descriptors: np.ndarray, shapemes: np.ndarray) -> np.ndarray:
    """The plain version of ``nearest_shapeme``."""
    x = np.asarray(descriptors, dtype=np.float32)
    c = np.asarray(shapemes, dtype=np.float32)
    # ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2; ||x||^2 does not change the argmin.
    scores = x @ c.T
    scores *= -2.0
    scores += (c * c).sum(axis=1)
    return scores.argmin(axis=1)


def shapeme_histograms(descriptors: np.ndarray, shapemes: np.ndarray) -> np.ndarray:
    """SH of a batch of frames.

    Parameters
    ----------
    descriptors : ndarray of shape (B, M, D)
    shapemes : ndarray of shape (K, D)

    Returns
    -------
    SH : ndarray of shape (B, K), float64, each row summing to 1.
    """
    B, M, D = descriptors.shape
    K = len(shapemes)
    idx = nearest_shapeme(descriptors.reshape(B * M, D), shapemes).reshape(B, M)
    flat = idx + (np.arange(B) * K)[:, None]
    return np.bincount(flat.ravel(), minlength=B * K).reshape(B, K) / float(M)


class ShapemeCodebook:
    """k-means codebook of K shapemes.

    Parameters
    ----------
    n_shapemes : int
        K.
    kmeans : {"minibatch", "full"}
        ``MiniBatchKMeans`` (default; the paper's ~200k vectors in about a second) or Lloyd
        ``KMeans``.
    max_samples : int
        Fit on a random subsample of at most this many shape contexts.
    seed : int

    Attributes
    ----------
    shapemes_ : ndarray of shape (K, D)
    """

    def __init__(self, *, n_shapemes: int = 32, kmeans: str = "minibatch",
                 max_samples: int = 200_000, seed: int = 0) -> None:
        self.n_shapemes = n_shapemes
        self.kmeans = kmeans
        self.max_samples = max_samples
        self.seed = seed

    def fit(self, X: np.ndarray) -> ShapemeCodebook:
        """X : ndarray of shape (N, D), the training shape contexts of all frames."""
        X = np.asarray(X, dtype=np.float32)
        if len(X) < self.n_shapemes:
            raise ValueError(f"need at least n_shapemes={self.n_shapemes} shape contexts, got {len(X)}")
        rng = np.random.default_rng(self.seed)
        if len(X) > self.max_samples:
            X = X[rng.choice(len(X), self.max_samples, replace=False)]
        if self.kmeans == "minibatch":
            km = MiniBatchKMeans(n_clusters=self.n_shapemes, random_state=self.seed, n_init=3,
                                 batch_size=4096, max_iter=100)
        else:
            km = KMeans(n_clusters=self.n_shapemes, random_state=self.seed, n_init=1)
        # One thread: the same centres (checked), and OpenMP/BLAS workers spinning against
        # other processes slow the fit down (docs/performance.md, *Small costs behind choices
        # in the code*).
        with threadpool_limits(1):
            km.fit(X)
        self.shapemes_ = km.cluster_centers_.astype(np.float32)
        return self

    def histograms(self, descriptors: np.ndarray) -> np.ndarray:
        """(B, M, D) shape contexts -> (B, K) shapeme histograms."""
        if not hasattr(self, "shapemes_"):
            raise NotFittedError("ShapemeCodebook is not fitted; call fit() first")
        return shapeme_histograms(descriptors, self.shapemes_)
