"""The folded-shape reader (flexstate.methods.events.foldshape): its numbers on shirt scenes built to have or
lack what they measure, their independence of pose, distance, light and pace, its classifier
against scikit-learn's GaussianNB, and the choice between the still-scene readers."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.naive_bayes import GaussianNB

from flexstate.methods.events.events import small_frames
from flexstate.methods.events.foldshape import (
    N_ALL,
    N_SHAPE,
    N_STAGE,
    NAMES,
    STAGE_COLS,
    STAGES,
    VAR_FLOOR,
    FoldWatch,
    MaskTrack,
    ShapeReadout,
    StageRule,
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
    assert np.array_equal(shape_features(np.zeros((3, 64, 64), np.uint8)), np.zeros(N_ALL))
    flat = np.full((40, 64, 64), 90, np.uint8)
    assert np.array_equal(shape_features(flat), np.zeros(N_ALL))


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
        assert r.action == a and r.final.reason == "final"
        if r.decision is not None:      # early, at a stage of the folds, stating its record
            assert r.decision.action == a and r.decision.reason == "early"
            assert r.decision.probability in set(back.readout.stages_.stated_.ravel())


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
    assert set(data) == {"shape"} and data["shape"].shape == (1, N_ALL)
    np.testing.assert_array_equal(data["shape"][0], shape_features(small_frames(frames)))
    refit = model.learn(data, "bad").refit()
    assert refit.reader == "shape" and refit.meta["fitted_episodes"] == 7


def _reference_masks(small: np.ndarray) -> np.ndarray:
    """The object's masks computed all at once (the reader's first, vectorised form)."""
    import cv2

    x = np.stack([cv2.GaussianBlur(f.astype(np.float32), (5, 5), 1.0) for f in small])
    ref = np.median(x[:5], 0)
    thr = cv2.threshold(np.clip(ref, 0, 255).astype(np.uint8), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[0]
    above = ref > thr
    bright = above.mean() <= 0.5
    table = ~above if bright else above
    g = np.median(x[:, table] / (ref[table] + 1e-3), axis=1)
    x = x / np.maximum(g, 1e-3)[:, None, None]
    return (x > thr) if bright else (x < thr)


def test_the_masks_frame_by_frame_are_those_of_the_whole_episode_at_once():
    small = small_frames(make_shirt_folds("good", np.random.default_rng(3), gain=0.8))
    track = MaskTrack()
    known = [track.add(f) for f in small]
    assert known[:6] == [0, 0, 0, 0, 5, 6]          # the first five fix the threshold, then one a frame
    np.testing.assert_array_equal(track.masks.astype(bool), _reference_masks(small))


def test_each_stage_is_read_on_the_frames_so_far_as_the_end_is_on_all():
    """On-line, a stage's numbers come at the first steady frame after its fold; they are the
    numbers a whole episode cut at that frame gives (brute force: a fresh reader on the cut)."""
    small = small_frames(make_shirt_folds("good", np.random.default_rng(8)))
    watch, at = FoldWatch(), {}
    for t, f in enumerate(small):
        k = watch.add(f)
        if k:
            at[k] = t
    assert sorted(at) == [1, 2, 3] and at[1] < at[2] < at[3] < len(small) - 1
    for k, t in at.items():
        cut = FoldWatch()
        for f in small[:t + 1]:
            cut.add(f)
        np.testing.assert_array_equal(watch.stages[k - 1], np.r_[t + 1.0, cut.numbers()])
        assert watch.stages[k - 1, 1 + NAMES.index("folds")] == k
    np.testing.assert_array_equal(shape_features(small), np.r_[watch.numbers(), watch.stages.ravel()])


def _stage_block(rows: np.ndarray, stage: int) -> np.ndarray:
    S = np.zeros((len(rows), STAGES * N_STAGE))
    S[:, (stage - 1) * N_STAGE] = 1.0
    S[:, (stage - 1) * N_STAGE + 1:stage * N_STAGE] = rows
    return S


def test_a_stage_decides_only_what_its_leave_one_out_record_vouches_for():
    """Hand-made stage numbers: after one fold the good shirts and half of the bad ones look
    alike (a bad fold that is not bad yet), the other bad ones are far off. The record: a
    'bad' called there is right, a 'good' is not: only 'bad' may be decided at that stage, at
    the precision its record shows, counted here by brute force with the same classifier."""
    rng = np.random.default_rng(4)
    good = rng.normal(0, 0.2, (10, N_SHAPE))
    bad = np.r_[rng.normal(0, 0.2, (5, N_SHAPE)), rng.normal(3, 0.5, (5, N_SHAPE))]
    X, y = np.r_[good, bad], np.r_[np.zeros(10, int), np.ones(10, int)]
    rule = StageRule().fit(_stage_block(X, 1), y, 2, target=0.8)
    assert rule.tau_[0, 0] > 1.0 and rule.tau_[0, 1] <= 1.0          # good never, bad may
    assert rule.tau_[1:].min() > 1.0 and rule.readouts[1] is None      # no episode reached stage 2
    loo = []
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        r = ShapeReadout().fit(X[keep][:, STAGE_COLS], y[keep], 2)     # a stage reads STAGE_NUMBERS
        loo.append(r.predict_proba(X[i][STAGE_COLS]))
    loo = np.array(loo)
    sel = (loo.argmax(1) == 1) & (loo[:, 1] >= rule.tau_[0, 1])
    assert rule.stated_[0, 1] == pytest.approx((np.sum(sel & (y == 1)) + 1) / (sel.sum() + 2))
    assert rule.decide(1, np.full(N_SHAPE, 3.0))[0] == 1
    assert rule.decide(1, np.zeros(N_SHAPE)) is None       # looks good so far: not yet said
    assert rule.decide(2, np.full(N_SHAPE, 3.0)) is None
    back = StageRule.from_arrays(rule.to_arrays(), 2)
    assert back.decide(1, np.full(N_SHAPE, 3.0)) == rule.decide(1, np.full(N_SHAPE, 3.0))
    # A file whose stages read every number (written before STAGE_NUMBERS) loads and reads them all.
    arrays = rule.to_arrays()
    full = ShapeReadout().fit(X, y, 2)
    old = {k: v for k, v in arrays.items() if not k.startswith("shape.stage1.")}
    old.update({"shape.stage1." + k[len("shape."):]: v for k, v in full.to_arrays().items()})
    was = StageRule.from_arrays(old, 2)
    assert list(was.cols_) == list(range(N_SHAPE)) and isinstance(was.readouts[0], ShapeReadout)
    x = np.full(N_SHAPE, 3.0)
    p = full.predict_proba(x)
    assert was.decide(1, x) == (1, float(rule.stated_[0, 1])) and p[1] >= rule.tau_[0, 1]
    mixed = dict(arrays)
    mixed.update({"shape.stage2." + k[len("shape."):]: v for k, v in full.to_arrays().items()})
    with pytest.raises(ValueError, match="widths"):
        StageRule.from_arrays(mixed, 2)


def test_the_daemon_and_classify_make_the_same_early_decision_and_old_files_still_load(tmp_path):
    from flexstate.io.persist import load_model, save_model
    from flexstate.methods.events.eventmethod import EventMethodModel

    rng = np.random.default_rng(11)
    seqs, labels = _shirts(rng, 5)
    model = EventMethodModel.fit(seqs, labels, reader="shape")
    assert model.readout.stages_ is not None and model.readout.stages_.can_decide
    frames = make_shirt_folds("bad", rng)
    whole = model.classify_frames(frames)
    reader = model.new_episode()
    fired = []
    for lo in range(0, len(frames), 7):        # batches as the daemon's pipeline makes them
        ev, missing = reader.evidence(frames[lo:lo + 7])
        for j in range(len(missing)):
            step = reader.step(ev[j], lo + j)
            if step.fired:
                fired.append(step.fired)
                assert step.posterior[step.fired.action_index] == pytest.approx(step.fired.probability)
    assert len(fired) == 1 and fired[0] == whole.decision and fired[0].frame < len(frames) - 1
    # ... and the same as the stage blocks of the whole episode's numbers say at once (evaluate's way)
    frame, c, p = model.readout.stages_.first(shape_features(small_frames(frames))[N_SHAPE:])
    assert (frame, c, p) == (fired[0].frame, fired[0].action_index, fired[0].probability)
    # A folded-shape file written before the stages: the final numbers only, no early decision.
    old = EventMethodModel.fit_from_features(np.stack([shape_features(small_frames(s))[:N_SHAPE] for s in seqs]),
                                             np.array([SHIRT_ACTIONS.index(a) for a in labels]),
                                             actions=SHIRT_ACTIONS, reader="shape")
    back = load_model(save_model(old, tmp_path / "old.flexmodel"))
    assert back.readout.stages_ is None and back.n_numbers == N_SHAPE
    r = back.classify_frames(frames)
    assert r.decision is None and r.final.reason in ("final", "novel")
