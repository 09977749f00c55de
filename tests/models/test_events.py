"""The fold-event reader (flexstate.methods.events.events): each of its four numbers on scenes built to have
or lack what it measures, its independence of the pace, and its classifier against
scikit-learn's nearest neighbours."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.neighbors import KNeighborsClassifier

from flexstate.methods.events.events import (
    N_FEATURES,
    SIDE,
    EventReadout,
    event_features,
    hand_free_stills,
    small_frames,
)
from synth import make_folds

FOLDS, LARGEST_AT, UNAIDED, UNDONE = range(N_FEATURES)


def _features(seed: int, action: str = "good", **kw) -> np.ndarray:
    return event_features(small_frames(make_folds(action, np.random.default_rng(seed), **kw)))


@pytest.mark.parametrize("seed", range(4))
def test_five_folds_with_the_largest_last_or_third(seed):
    good, bad = _features(seed, "good"), _features(seed, "bad")
    assert good[FOLDS] == bad[FOLDS] == 5
    assert good[LARGEST_AT] == 1.0          # the largest of five is the last
    assert bad[LARGEST_AT] == 0.5           # the third of five
    assert good[UNAIDED] == bad[UNAIDED] == 0


@pytest.mark.parametrize("seed", range(3))
def test_a_fold_left_out_is_one_fold_fewer(seed):
    f = _features(seed, order=(0, 1, 2, 4))
    assert f[FOLDS] == 4 and f[LARGEST_AT] == 1.0


def test_the_hand_free_stills_are_the_pauses_between_folds():
    frames = small_frames(make_folds("good", np.random.default_rng(7)))
    from flexstate.methods.events.events import _prepare

    x, a = _prepare(frames)
    runs = hand_free_stills(x, a)
    assert len(runs) == 6                     # before the first fold, after each of five
    # no arm in view in any of them: the bottom border looks as at the start
    start = x[:5, -4:].mean(0)
    assert all(np.abs(x[t:u, -4:].mean(0) - start).max() < 6 for t, u in runs)


def test_the_pace_does_not_change_the_course():
    """The same routine done at twice the pace and at 1.5 x it: the counts and the order are
    the same (what a reader indexed by time since the start cannot have)."""
    for seed in range(4):
        slow, fast = _features(seed, pace=2.0), _features(seed, pace=1.0)
        assert slow[FOLDS] == fast[FOLDS] == 5
        assert slow[LARGEST_AT] == fast[LARGEST_AT] == 1.0
        assert slow[UNAIDED] == fast[UNAIDED] == 0


def test_a_pause_shorter_than_a_still_run_is_not_seen():
    """The reader's limit (README): a pause between folds must outlast MIN_STILL frames plus
    the motion energy's LAG; at 0.6 x the pace (pauses of 5-10 frames) some folds merge."""
    from flexstate.methods.events.events import LAG, MIN_STILL

    assert MIN_STILL + LAG == 8
    counts = [_features(seed, pace=0.6)[FOLDS] for seed in range(4)]
    assert min(counts) < 5 and max(counts) <= 5


def test_a_fold_undone_and_redone_shows_as_undoing():
    plain = [_features(s)[UNDONE] for s in range(4)]
    redone = [_features(s, redo=2)[UNDONE] for s in range(4)]
    assert min(redone) > max(plain)


def test_a_flap_that_settles_with_no_arm_in_view_is_counted():
    assert all(_features(s, unaided=4)[UNAIDED] >= 1 for s in range(3))
    assert all(_features(s)[UNAIDED] == 0 for s in range(3))


def test_too_short_or_motionless_episodes_give_zeros_not_errors():
    assert np.array_equal(event_features(np.zeros((3, SIDE, SIDE), np.uint8)), np.zeros(N_FEATURES))
    rng = np.random.default_rng(0)
    still = np.clip(100 + rng.normal(0, 2, (60, SIDE, SIDE)), 0, 255).astype(np.uint8)
    assert event_features(still)[FOLDS] == 0


def test_small_frames_are_4x4_means():
    rng = np.random.default_rng(0)
    f = rng.integers(0, 256, (2, 256, 256), dtype=np.uint8)
    s = small_frames(f)
    assert s.shape == (2, SIDE, SIDE) and s.dtype == np.uint8
    means = f.reshape(2, SIDE, 4, SIDE, 4).mean((2, 4))
    assert np.abs(s - means).max() <= 1.0      # up to a grey level of double rounding


# -- the classifier -----------------------------------------------------------------------
def _cloud(seed: int, n: int = 14):
    rng = np.random.default_rng(seed)
    y = np.arange(n) % 2
    X = rng.normal(0, 1, (n, N_FEATURES)) * [1, 0.3, 0.5, 0.2] + y[:, None] * [0.8, 0.4, 0.0, 0.3]
    return X, y


@pytest.mark.parametrize("seed", range(5))
def test_predictions_are_scikit_learns_distance_weighted_3_nearest_neighbours(seed):
    X, y = _cloud(seed)
    r = EventReadout().fit(X, y, 2)
    mu, sd = X.mean(0), X.std(0)
    ref = KNeighborsClassifier(3, weights="distance").fit((X - mu) / sd, y)
    Z = np.random.default_rng(seed + 100).normal(0, 1, (20, N_FEATURES))
    np.testing.assert_allclose([r.predict_proba(z) for z in Z], ref.predict_proba((Z - mu) / sd), atol=1e-12)
    # leave one out, brute force
    loo = [KNeighborsClassifier(3, weights="distance").fit(np.delete((X - mu) / sd, i, 0), np.delete(y, i))
           .predict(((X[i] - mu) / sd)[None])[0] for i in range(len(y))]
    assert np.array_equal(r.loo_pred_, loo)
    recall = [np.mean(np.array(loo)[y == c] == c) for c in (0, 1)]
    assert r.loo_balanced_accuracy_ == pytest.approx(np.mean(recall), abs=1e-4)
    for c in (0, 1):
        answered = np.array(loo) == c
        assert r.precision_[c] == pytest.approx((np.sum(answered & (y == c)) + 1) / (answered.sum() + 2))


def test_arrays_round_trip_and_bad_arrays_are_refused():
    X, y = _cloud(1)
    r = EventReadout().fit(X, y, 2)
    back = EventReadout.from_arrays({k: v.copy() for k, v in r.to_arrays().items()}, 2)
    z = X[0] + 0.1
    assert np.array_equal(r.predict_proba(z), back.predict_proba(z))
    assert back.loo_balanced_accuracy_ == r.loo_balanced_accuracy_
    bad = dict(r.to_arrays(), **{"events.mu": np.zeros(3)})
    with pytest.raises(ValueError, match="inconsistent"):
        EventReadout.from_arrays(bad, 2)
    bad = dict(r.to_arrays(), **{"events.y": np.full(len(y), 5)})
    with pytest.raises(ValueError, match="out of range"):
        EventReadout.from_arrays(bad, 2)


def test_learning_adds_an_episode_and_a_refit_uses_it(tmp_path):
    """On-line learning with the events method: an outcome adds the episode's four
    numbers; a refit is the fit on all of them; both survive the model file."""
    from flexstate.io.persist import load_model, save_model
    from flexstate.methods.events.eventmethod import EventMethodModel
    from synth import FOLD_ACTIONS

    rng = np.random.default_rng(4)
    model = EventMethodModel.fit([make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(3)],
                                 [a for a in FOLD_ACTIONS for _ in range(3)])
    frames = make_folds("bad", rng)
    reader = model.new_episode(record=True)
    ev, _ = reader.evidence(frames)
    for t in range(len(frames)):
        reader.step(ev[t], t)
    data = reader.learning_data()
    assert data["events"].shape == (1, N_FEATURES)
    np.testing.assert_array_equal(data["events"][0], event_features(small_frames(frames)))
    learnt = model.learn(data, "bad")
    assert learnt.model_id == model.model_id and len(learnt.training) == 7
    refit = load_model(save_model(learnt, tmp_path / "l.flexmodel")).refit()
    X = np.concatenate([model.training.arrays_of("events")[i] for i in range(6)] + [data["events"]])
    y = np.array([model.actions.index(a) for a in model.training.labels()] + [model.actions.index("bad")])
    direct = EventMethodModel.fit_from_features(X, y, actions=model.actions)
    assert refit.model_id == direct.model_id != model.model_id
    assert refit.meta["refits"] == 1 and refit.meta["lineage"][-1] == model.model_id
    assert model.new_episode().learning_data() is None       # not recording


def test_an_episode_unlike_every_training_episode_is_unknown():
    """Trained on five-fold routines: a table where nothing is folded, or one folded once,
    ends "unknown" (reason novel); new five-fold routines do not."""
    from flexstate.methods.events.eventmethod import EventMethodModel
    from synth import FOLD_ACTIONS

    rng = np.random.default_rng(8)
    model = EventMethodModel.fit([make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(6)],
                                 [a for a in FOLD_ACTIONS for _ in range(6)])
    assert model.readout.novelty_[0] > 0
    seen = [model.classify_frames(make_folds(a, rng)) for a in FOLD_ACTIONS for _ in range(2)]
    assert not any(r.novel for r in seen) and all(r.final.reason == "final" for r in seen)
    nothing = np.clip(110 + rng.normal(0, 2, (150, SIDE, SIDE)), 0, 255).astype(np.uint8)
    once = make_folds("good", rng, order=(4,))
    for frames in (nothing, once):
        r = model.classify_frames(frames)
        assert r.novel and r.action == "unknown" and r.final.reason == "novel" and r.final.action_index == -1
        assert r.decision is None


def test_an_episode_longer_than_the_cap_keeps_its_first_frames_and_counts_the_rest(monkeypatch):
    import flexstate.methods.events.eventmethod as em

    rng = np.random.default_rng(9)
    model = em.EventMethodModel.fit([make_folds(a, rng) for a in ("bad", "good") for _ in range(3)],
                                    ["bad"] * 3 + ["good"] * 3)
    frames = make_folds("good", rng)
    monkeypatch.setattr(em, "MAX_EVENT_FRAMES", 100)
    reader = model.new_episode()
    ev, _ = reader.evidence(frames)
    for t in range(len(frames)):
        reader.step(ev[t], t)
    assert reader.dropped == len(frames) - 100
    np.testing.assert_array_equal(reader.features(), event_features(small_frames(frames[:100])))
    assert reader.final(len(frames) - 1) is not None
