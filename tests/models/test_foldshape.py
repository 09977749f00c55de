"""The folded-shape reader (flexstate.methods.events.foldshape): its numbers on shirt scenes built to have or
lack what they measure, their independence of pose, distance, light and pace, its classifier
against scikit-learn's GaussianNB, and the choice between the still-scene readers."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.naive_bayes import GaussianNB

from flexstate.methods.events.events import small_frames
from flexstate.methods.events.foldshape import (
    N_SHAPE,
    NAMES,
    VAR_FLOOR,
    ShapeReadout,
    plateaus,
    shape_features,
)
from synth import SHIRT_ACTIONS, make_folds, make_shirt_folds

IX = {n: i for i, n in enumerate(NAMES)}


def _f(action: str, seed: int, **kw) -> np.ndarray:
    return shape_features(small_frames(make_shirt_folds(action, np.random.default_rng(seed), **kw)))


@pytest.mark.parametrize("seed", range(3))
def test_three_folds_the_top_one_last_or_first(seed):
    good, bad = _f("good", seed), _f("bad", seed)
    assert good[IX["folds"]] == bad[IX["folds"]] == 3
    assert good[IX["top_last"]] == 1.0 and bad[IX["top_last"]] == 0.0
    assert good[IX["last_dy"]] < 0 < bad[IX["last_dy"]]       # the top's part vanished last / a side's
    assert 0.15 < good[IX["area_ratio"]] < 0.4                  # folded to a quarter or so of the flat shirt


def test_a_shirt_that_never_folds_has_no_folds_and_its_whole_area():
    f = _f("good", 0, order=())
    assert f[IX["folds"]] == 0 and f[IX["area_ratio"]] == pytest.approx(1.0, abs=0.05)


def test_an_incomplete_fold_leaves_another_outline():
    done, stood = _f("good", 4), _f("good", 4, stop={"right": 120.0})
    assert abs(done[IX["area_ratio"]] - stood[IX["area_ratio"]]) > 0.03
    assert stood[IX["top_last"]] == 1.0          # the course is the same


@pytest.mark.parametrize("shift", [{"angle": 20.0}, {"angle": -15.0, "scale": 0.8}, {"gain": 0.75}, {"pace": 1.8}])
def test_pose_distance_light_and_pace_leave_the_numbers(shift):
    """The same routine (same seed) turned, nearer or farther, darker, slower: the course and
    the outline relative to the flat shirt stay (when the last fold comes, as a fraction of
    the episode, may move with the pace)."""
    base, moved = _f("good", 7), _f("good", 7, **shift)
    for name in ("folds", "top_last"):
        assert moved[IX[name]] == base[IX[name]], name
    for name, tol in (("area_ratio", 0.05), ("width", 0.06), ("height", 0.06), ("asymmetry", 0.12)):
        assert moved[IX[name]] == pytest.approx(base[IX[name]], abs=tol), name


def test_too_few_frames_or_no_object_give_zeros():
    assert np.array_equal(shape_features(np.zeros((3, 64, 64), np.uint8)), np.zeros(N_SHAPE))
    flat = np.full((40, 64, 64), 90, np.uint8)
    assert np.array_equal(shape_features(flat), np.zeros(N_SHAPE))


def test_plateaus_are_runs_of_a_steady_area():
    area = np.r_[np.full(20, 1.0), np.linspace(1.0, 0.6, 10), np.full(15, 0.6), np.full(3, 0.3)]
    assert plateaus(area, 1.0) == [(0, 21), (29, 45)]


def test_the_classifier_is_gaussian_naive_bayes_on_the_standardised_numbers():
    rng = np.random.default_rng(0)
    X = np.r_[rng.normal(0, 0.3, (8, N_SHAPE)), rng.normal(1, 2.0, (8, N_SHAPE))]
    y = np.r_[np.zeros(8, int), np.ones(8, int)]
    r = ShapeReadout().fit(X, y, 2)
    ref = GaussianNB(var_smoothing=VAR_FLOOR).fit(r.X_, y)
    Z = rng.normal(0.5, 1.5, (20, N_SHAPE))
    ours = np.array([r.predict_proba(z) for z in Z])
    np.testing.assert_allclose(ours, ref.predict_proba((Z - r.mu_) / r.sd_), rtol=1e-9, atol=1e-12)
    # leave one out, brute force: a GaussianNB on the others' standardised numbers
    loo = [int(GaussianNB(var_smoothing=VAR_FLOOR).fit(np.delete(r.X_, i, 0), np.delete(y, i)).predict(r.X_[i:i + 1])[0])
           for i in range(len(y))]
    assert r.loo_pred_.tolist() == loo
    back = ShapeReadout.from_arrays({k: v.copy() for k, v in r.to_arrays().items()}, 2)
    np.testing.assert_array_equal(back.predict_proba(Z[0]), r.predict_proba(Z[0]))
    bad = dict(r.to_arrays(), **{"shape.sd": np.zeros(N_SHAPE)})
    with pytest.raises(ValueError):
        ShapeReadout.from_arrays(bad, 2)


def _shirts(rng, n):
    seqs, labels = [], []
    for a in SHIRT_ACTIONS:
        for _ in range(n):
            seqs.append(make_shirt_folds(a, rng, angle=float(rng.uniform(-20, 20)), scale=float(rng.uniform(0.85, 1.1))))
            labels.append(a)
    return seqs, labels


def test_with_no_arm_in_view_the_shape_reader_is_chosen_and_reads_new_shirts(tmp_path):
    from flexstate.io.persist import load_model, save_model
    from flexstate.methods.events.eventmethod import EventMethodModel

    rng = np.random.default_rng(11)
    seqs, labels = _shirts(rng, 5)
    model = EventMethodModel.fit(seqs, labels, reader=None)
    est = model.meta["estimates"]
    assert model.reader == "shape" and est["candidates"]["shape"] >= 0.9 > est["candidates"]["events"]
    back = load_model(save_model(model, tmp_path / "s.flexmodel"))
    assert back.reader == "shape" and back.model_id == model.model_id
    for a in SHIRT_ACTIONS:
        r = back.classify_frames(make_shirt_folds(a, rng, angle=10.0))
        assert r.action == a and r.final.reason == "final" and r.decision is None


def test_with_arms_at_the_border_the_fold_events_stay_chosen():
    from flexstate.methods.events.eventmethod import EventMethodModel
    from synth import FOLD_ACTIONS

    rng = np.random.default_rng(5)
    model = EventMethodModel.fit([make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(5)],
                                 [a for a in FOLD_ACTIONS for _ in range(5)], reader=None)
    assert model.reader == "events" and model.meta["estimates"]["candidates"]["events"] == 1.0


def test_learning_with_the_shape_reader_keeps_its_numbers():
    from flexstate.methods.events.eventmethod import EventMethodModel

    rng = np.random.default_rng(12)
    seqs, labels = _shirts(rng, 3)
    model = EventMethodModel.fit(seqs, labels, reader="shape")
    frames = make_shirt_folds("bad", rng)
    reader = model.new_episode(record=True)
    ev, _ = reader.evidence(frames)
    for t in range(len(frames)):
        reader.step(ev[t], t)
    data = reader.learning_data()
    assert set(data) == {"shape"} and data["shape"].shape == (1, N_SHAPE)
    np.testing.assert_array_equal(data["shape"][0], shape_features(small_frames(frames)))
    refit = model.learn(data, "bad").refit()
    assert refit.reader == "shape" and refit.meta["fitted_episodes"] == 7
