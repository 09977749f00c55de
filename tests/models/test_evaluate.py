"""The evaluation protocol's single-frame probe: it must find the one moment that tells."""

import numpy as np

from flexstate.config import preset
from flexstate.evaluation.evaluate import Evaluation, evaluate, probe_summary
from flexstate.methods.paper.classify import SequenceFeatures

CFG = preset("dynamic").replace(stride=1, n_shapemes=6, n_states=3, n_components=2)


def _sequence(action: str, rng: np.random.Generator) -> SequenceFeatures:
    """Shape contexts near one of three centres. Both actions draw them alike, except in the
    middle fifth of the sequence (relative time 0.4-0.6, whatever its length), where action
    'b' shows centre 2 only: the one moment a single frame tells the actions apart."""
    T, M, D = int(rng.integers(24, 40)), 20, 6
    centres = np.eye(3, D) * 4.0
    which = rng.integers(0, 3, size=(T, M))
    lo, hi = round(0.4 * (T - 1)), round(0.6 * (T - 1))
    if action == "b":
        which[lo:hi + 1] = 2
    else:
        which[lo:hi + 1] = rng.integers(0, 2, size=(hi + 1 - lo, M))
    # Two frames without evidence at the end (too few edge points in the pipeline). Their
    # contents would give the action away; the probe must skip them, as the filter does.
    which = np.concatenate([which, np.full((2, M), 2 if action == "b" else 0)])
    desc = centres[which] + rng.normal(0, 0.3, (T + 2, M, D))
    missing = np.zeros(T + 2, bool)
    missing[-2:] = True
    return SequenceFeatures(desc.astype(np.float32), missing, np.arange(T + 2))


def test_single_frame_probe_finds_the_telling_moment_and_ends_at_the_last_frame_baseline():
    rng = np.random.default_rng(0)
    labels = ["a"] * 9 + ["b"] * 9
    feats = [_sequence(a, rng) for a in labels]
    ev = evaluate(feats, labels, CFG, repeats=4, train_per_class=6, probe_positions=21)
    pos, rate = np.array(ev.single_frame_positions), np.array(ev.single_frame_rate)
    np.testing.assert_allclose(pos, np.linspace(0, 1, 21))
    assert rate[pos == 0.5][0] >= 0.9
    assert rate[(pos <= 0.25) | (pos >= 0.75)].mean() <= 0.7          # chance is 0.5
    best_pos, best_rate = ev.best_single_frame()
    assert 0.4 <= best_pos <= 0.6 and best_rate == rate.max()
    # Position 1 is the last frame *with evidence*, not the telling missing ones after it.
    assert rate[-1] <= 0.8 and ev.grid[0].last_frame_svm_balanced_accuracy == rate[-1]
    assert f"position {best_pos:.2f}" in probe_summary(ev)
    # It survives the JSON round trip of results.json.
    back = Evaluation.from_dict(ev.to_dict())
    assert back.single_frame_rate == ev.single_frame_rate and back.best_single_frame() == (best_pos, best_rate)


def test_random_splits_draw_each_action_apart_and_are_shared_by_both_protocols():
    """The paper's splits: per repeat k of each action train, the rest test, disjoint, one
    generator over all repeats (so seed s gives the same splits to evaluate and compare)."""
    import inspect

    from flexstate.evaluation import early
    from flexstate.evaluation import evaluate as ev
    from flexstate.evaluation.evaluate import random_splits

    labels = ["b"] * 9 + ["a"] * 12 + ["c"] * 7
    splits = random_splits(labels, 6, 4, seed=5)
    assert splits == random_splits(labels, 6, 4, seed=5) != random_splits(labels, 6, 4, seed=6)
    for train, test in splits:
        assert sorted(train + test) == list(range(len(labels)))
        assert {a: sum(labels[i] == a for i in train) for a in "abc"} == {"a": 4, "b": 4, "c": 4}
    assert len({tuple(t) for t, _ in splits}) == 6
    # one implementation: the two protocols draw no splits of their own
    assert "permutation" not in inspect.getsource(early.compare)
    assert "permutation" not in inspect.getsource(ev.evaluate)
