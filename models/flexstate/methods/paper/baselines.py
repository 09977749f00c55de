"""The baselines the paper's method is compared with: its two SVMs (a bag of states, no
temporal order; the last frame's shape alone) and a model-free sequence baseline
(1-nearest-neighbour under dynamic time warping) that says what the features carry.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "BagOfStatesSVM",
    "LastFrameSVM",
    "NearestSequenceDTW",
    "dtw_distance",
    "state_histograms",
]


def state_histograms(states: Sequence[np.ndarray], n_states: int, t: int | None = None
                     ) -> np.ndarray:
    """Bag of states: normalised histogram of the hard states of frames 1..t; (N, R)."""
    out = np.zeros((len(states), n_states))
    for i, s in enumerate(states):
        s = np.asarray(s)[:t]
        s = s[s >= 0]
        if len(s):
            out[i] = np.bincount(s, minlength=n_states) / len(s)
    return out


class BagOfStatesSVM:
    """SVM on the histogram of states over frames 1..t (paper's baseline: no temporal order)."""

    def __init__(self, *, n_states: int, C: float = 1.0) -> None:
        self.n_states = n_states
        self.C = C

    def fit(self, states: Sequence[np.ndarray], labels: Sequence[str]) -> BagOfStatesSVM:
        from sklearn.svm import SVC

        self.svm_ = SVC(kernel="rbf", C=self.C, gamma="scale").fit(
            state_histograms(states, self.n_states), list(labels))
        return self

    def predict(self, states: Sequence[np.ndarray], t: int | None = None) -> np.ndarray:
        return self.svm_.predict(state_histograms(states, self.n_states, t))


class LastFrameSVM:
    """SVM on the shapeme histogram of a sequence's last frame (single-frame shape only)."""

    def __init__(self, *, C: float = 1.0) -> None:
        self.C = C

    def fit(self, last_sh: np.ndarray, labels: Sequence[str]) -> LastFrameSVM:
        from sklearn.svm import SVC

        self.svm_ = SVC(kernel="rbf", C=self.C, gamma="scale").fit(last_sh, list(labels))
        return self

    def predict(self, last_sh: np.ndarray) -> np.ndarray:
        return self.svm_.predict(last_sh)


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Dynamic time warping distance between two sequences of vectors ``(n, K)``, ``(m, K)``:
    the least total L1 cost of a monotone alignment of all frames of both (steps (1,0),
    (0,1), (1,1)), divided by ``n + m`` so that sequences of different lengths compare.

    Filled one anti-diagonal at a time (cells on a diagonal depend only on the two before),
    so the inner loop is numpy over a diagonal, not Python over cells.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n, m = len(a), len(b)
    if n == 0 or m == 0:
        raise ValueError(f"DTW needs two non-empty sequences, got lengths {n} and {m}")
    cost = np.abs(a[:, None, :] - b[None, :, :]).sum(axis=2)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for d in range(2, n + m + 1):                # cells (i, j), 1-based, with i + j = d
        i = np.arange(max(1, d - m), min(n, d - 1) + 1)
        j = d - i
        D[i, j] = cost[i - 1, j - 1] + np.minimum(np.minimum(D[i - 1, j], D[i, j - 1]), D[i - 1, j - 1])
    return float(D[n, m] / (n + m))


class NearestSequenceDTW:
    """1-nearest-neighbour on whole sequences of shapeme histograms under DTW.

    Not in the paper: a model-free check of how much the per-frame features say about the
    action at all, order included, with no states and no transition counts. If it is no
    better than the HMM, the states are not what loses the information.
    """

    def fit(self, sequences: Sequence[np.ndarray], labels: Sequence[str]) -> NearestSequenceDTW:
        if len(sequences) != len(labels) or not len(sequences):
            raise ValueError(f"{len(sequences)} sequences but {len(labels)} labels")
        self.sequences_ = [np.asarray(s) for s in sequences]
        self.labels_ = list(labels)
        return self

    def predict(self, sequences: Sequence[np.ndarray]) -> np.ndarray:
        return np.array([self.labels_[int(np.argmin([dtw_distance(s, t) for t in self.sequences_]))]
                         for s in sequences])
