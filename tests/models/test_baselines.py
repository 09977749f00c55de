"""The baselines: the paper's bag-of-states SVM, and 1-NN under dynamic time warping."""

import numpy as np
import pytest

from flexstate.methods.paper.baselines import (
    BagOfStatesSVM,
    NearestSequenceDTW,
    dtw_distance,
    state_histograms,
)


def test_bag_of_states_histograms_ignore_order():
    s1, s2 = np.array([0, 0, 1, 1]), np.array([1, 1, 0, 0])
    h = state_histograms([s1, s2, np.array([-1, 2])], 3)
    assert np.array_equal(h[0], h[1]) and h[2].tolist() == [0, 0, 1]
    assert state_histograms([s1], 3, t=2)[0].tolist() == [1, 0, 0]
    svm = BagOfStatesSVM(n_states=3).fit([s1, s2] * 3, ["x", "y"] * 3)
    # Same histogram, different order: the bag of states cannot tell them apart.
    assert svm.predict([s1])[0] == svm.predict([s2])[0]


def _dtw_brute(a, b):
    """The textbook recursion, cell by cell."""
    n, m = len(a), len(b)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            D[i, j] = np.abs(a[i - 1] - b[j - 1]).sum() + min(D[i - 1, j], D[i, j - 1], D[i - 1, j - 1])
    return D[n, m] / (n + m)


def test_dtw_distance_matches_the_cell_by_cell_recursion_and_a_hand_worked_case():
    rng = np.random.default_rng(3)
    for n, m in [(1, 1), (1, 6), (6, 1), (5, 9), (17, 12)]:
        a, b = rng.random((n, 3)), rng.random((m, 3))
        assert dtw_distance(a, b) == pytest.approx(_dtw_brute(a, b), rel=1e-12)
        assert dtw_distance(a, b) == pytest.approx(dtw_distance(b, a), rel=1e-12)
    # 0,1,2 against 0,0,1,1,2: every frame has an exact partner, so the cost is 0; against
    # 0,2,1 the best alignment pays |1-2| + |2-1| = 2 over 3 + 3 frames.
    x = np.array([[0.0], [1.0], [2.0]])
    assert dtw_distance(x, np.array([[0.0], [0.0], [1.0], [1.0], [2.0]])) == 0.0
    assert dtw_distance(x, np.array([[0.0], [2.0], [1.0]])) == pytest.approx(2 / 6)
    with pytest.raises(ValueError, match="non-empty"):
        dtw_distance(x, np.zeros((0, 1)))


def test_nearest_sequence_dtw_reads_order_under_different_speeds():
    # Two actions visit the same three shapes in opposite order, four frames each: the same
    # bag of frames, so only the order tells them apart. Test sequences are played at other
    # speeds, which DTW absorbs.
    A, B, C = np.eye(3)

    def play(shapes, lengths):
        return np.concatenate([np.repeat(s[None], k, axis=0) for s, k in zip(shapes, lengths, strict=True)])

    train = [play([A, B, C], [4, 4, 4]), play([C, B, A], [4, 4, 4])]
    nn = NearestSequenceDTW().fit(train, ["abc", "cba"])
    test = [play([A, B, C], [2, 9, 3]), play([C, B, A], [7, 2, 2]), play([A, B, C], [10, 1, 1])]
    assert list(nn.predict(test)) == ["abc", "cba", "abc"]
    with pytest.raises(ValueError):
        NearestSequenceDTW().fit(train, ["abc"])
