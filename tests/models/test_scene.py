"""Knowing the scene: features of a lab's first frame, the novelty test, and what an episode in
a novel scene gets through the flex reader (no early decision, the final answer still)."""

from __future__ import annotations

import numpy as np
import pytest

from flexstate.config import FlexConfig
from flexstate.io.persist import load_model, save_model
from flexstate.methods.flex.flexmethod import NOVEL_SCENE, FlexMethodModel
from flexstate.methods.flex.scene import (
    FEATURES,
    HEAD,
    MAX_KNOWN,
    N_FEATURES,
    TOLERANCE,
    SceneModel,
    first_frames_features,
    leave_one_out_distances,
    nearest_distances,
)
from synth import MOTIONS, lab_scene, make_motion

F = {name: i for i, name in enumerate(FEATURES)}


@pytest.fixture(scope="module")
def lab():
    rng = np.random.default_rng(0)
    known = np.array([first_frames_features(lab_scene(rng)) for _ in range(12)])
    return SceneModel().fit(known), known.mean(0), rng


@pytest.mark.parametrize("shift, moved, still, novel", [
    ({}, (), ("brightness", "contrast", "area", "cx", "texture"), False),
    ({"room": 62, "cloth": 192}, (), ("contrast", "area", "cx"), False),             # 2 grey levels: noise
    # a darker room: the light's floor is twice the others' (the read-out takes the light in its
    # stride), so it is the object's contrast that moves past its floor and makes it novel
    ({"room": 36, "cloth": 114}, ("contrast",), ("area", "cx", "cy"), True),
    ({"room": 40, "cloth": 170}, (), ("contrast", "area", "cx"), False),             # the light alone, contrast held
    ({"cloth": 120}, ("contrast",), ("area", "cx"), True),                             # a darker cloth
    ({"distance": 0.7}, ("area", "sx", "sy"), ("cx",), True),                         # the camera closer
    ({"dx": 0.12}, ("cx",), ("area", "contrast", "cy"), True),                        # the camera turned
    ({"backdrop": 5, "relief": 90}, ("texture",), ("area", "cx", "cy"), True),       # another background
    ({"backdrop": 5}, (), ("texture", "area", "cx"), False),                          # its pattern alone
])
def test_one_shift_at_a_time(lab, shift, moved, still, novel):
    """Each lab setting shifted alone moves the numbers it should (by more than their floor)
    and leaves the others within it; the scene is novel exactly when something moved."""
    model, centre, rng = lab
    x = first_frames_features(lab_scene(rng, **shift))
    z = np.abs(x - centre) / TOLERANCE
    for name in moved:
        assert z[F[name]] > 2, (name, z[F[name]])
    for name in still:
        assert z[F[name]] < 1, (name, z[F[name]])
    assert model.is_novel(x) is novel, model.distance(x)


def test_nearest_distance_and_threshold_against_brute_force():
    rng = np.random.default_rng(3)
    X = rng.normal(0, 0.05, (9, N_FEATURES))
    Q = rng.normal(0, 0.05, (5, N_FEATURES))
    scale = np.maximum(X.std(0), TOLERANCE)
    brute = [min(max(abs(q[k] - x[k]) / scale[k] for k in range(N_FEATURES)) for x in X) for q in Q]
    np.testing.assert_allclose(nearest_distances(X, Q, scale), brute, rtol=1e-12)
    loo = [min(max(abs(X[i, k] - X[j, k]) / scale[k] for k in range(N_FEATURES))
               for j in range(len(X)) if j != i) for i in range(len(X))]
    np.testing.assert_allclose(leave_one_out_distances(X, scale), loo, rtol=1e-12)
    m = SceneModel(margin=1.5, min_threshold=0.0).fit(X)
    assert m.threshold_ == pytest.approx(1.5 * max(loo))
    for q, d in zip(Q, brute, strict=True):
        assert m.is_novel(q) == (d > m.threshold_)
    assert SceneModel(min_threshold=50.0).fit(X).threshold_ == 50.0
    grown = m.added(Q)
    assert len(grown.X_) == 14 and len(m.X_) == 9 and not grown.is_novel(Q[0])


# -- through the flex reader ----------------------------------------------------------------
FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, k=2, evidence_penalty=1.0)


def _labelled(rng, n, darker=0):
    seqs = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(n)]
    if darker:   # the same motions filmed in a darker room: every grey level scaled down
        seqs = [(s.astype(np.float32) * (1 - darker / 255)).astype(np.uint8) for s in seqs]
    return seqs, [a for a in MOTIONS for _ in range(n)]


@pytest.fixture(scope="module")
def flex():
    seqs, labels = _labelled(np.random.default_rng(0), 10)
    return FlexMethodModel.fit(seqs, labels, FLEX)


def test_a_novel_scene_gets_no_early_decision_but_its_final_answer(flex):
    rng = np.random.default_rng(5)
    same, _ = _labelled(rng, 4)
    res = [flex.classify_frames(s) for s in same]
    assert sum(r.unknown_reason is None for r in res) >= 7
    assert sum(r.decision is not None for r in res) >= 6       # the known scene decides early
    dark, _ = _labelled(rng, 4, darker=40)
    answered = 0
    for s in dark:
        r = flex.classify_frames(s)
        assert r.unknown_reason == NOVEL_SCENE and r.novel and r.decision is None
        # the read-out's own novelty does not veto the final answer in a novel scene
        assert r.final is not None and r.final.reason == "final" and r.final.action in MOTIONS
        answered += 1
    assert answered == len(dark) == 8
    reader = flex.new_episode()
    ev, _ = reader.evidence(dark[0][:3])          # decided on the first frame
    steps = [reader.step(e, t) for t, e in enumerate(ev)]
    assert all(s.unknown_reason == NOVEL_SCENE and s.novel for s in steps)


def test_told_outcomes_of_a_new_scene_make_it_known_at_the_refit(flex, tmp_path):
    rng = np.random.default_rng(6)
    dark, labels = _labelled(rng, 3, darker=40)
    m = flex
    for s, lab in zip(dark, labels, strict=True):
        reader = m.new_episode(record=True)
        ev, _ = reader.evidence(s)
        for t, e in enumerate(ev):
            reader.step(e, t)
        data = reader.learning_data()
        assert data is not None and data["scene"].shape == (N_FEATURES,)
        m = m.learn(data, lab)
    # learnt, not yet refitted: still novel (the read-out that would decide has not seen it)
    assert len(m.scene_pending) == 6 and m.model_id == flex.model_id
    test, _ = _labelled(rng, 2, darker=40)
    assert flex.classify_frames(test[0]).unknown_reason == NOVEL_SCENE
    assert m.classify_frames(test[0]).unknown_reason == NOVEL_SCENE
    # the pending scenes travel in the model file (the refit runs on a saved copy)
    m = load_model(save_model(m, tmp_path / "learnt.flexmodel"))
    assert len(m.scene_pending) == 6
    new = m.refit()
    assert new is not None and len(new.scene.X_) == len(flex.scene.X_) + 6 and len(new.scene_pending) == 0
    assert sum(new.classify_frames(s).unknown_reason is None for s in test) >= 3


def test_a_model_without_scenes_never_says_novel_scene(flex, tmp_path):
    old = FlexMethodModel(config=flex.config, actions=flex.actions, polarity=flex.polarity,
                          readout=flex.readout, rule=flex.rule, meta=flex.meta)
    loaded = load_model(save_model(old, tmp_path / "old.flexmodel"))
    assert loaded.scene is None and loaded.model_id == old.model_id != flex.model_id
    dark, _ = _labelled(np.random.default_rng(7), 1, darker=40)
    assert loaded.classify_frames(dark[0]).unknown_reason is None
    back = load_model(save_model(flex, tmp_path / "new.flexmodel"))
    np.testing.assert_array_equal(back.scene.X_, flex.scene.X_)
    assert back.model_id == flex.model_id and back.scene.threshold_ == flex.scene.threshold_


def test_many_scenes_in_blocks_and_a_bounded_memory():
    rng = np.random.default_rng(4)
    X = rng.normal(0, 0.05, (600, N_FEATURES))
    scale = np.maximum(X.std(0), TOLERANCE)
    D = (np.abs(X[:, None] - X[None]) / scale).max(2)     # the whole matrix, as a reference
    np.fill_diagonal(D, np.inf)
    np.testing.assert_allclose(leave_one_out_distances(X, scale), D.min(1), rtol=1e-12)
    m = SceneModel().fit(X[:HEAD + 10])
    told = rng.normal(1.0, 0.05, (MAX_KNOWN, N_FEATURES))
    grown = m.added(told)                                  # beyond the bound: head and newest stay
    assert len(grown.X_) == MAX_KNOWN and len(m.X_) == HEAD + 10
    np.testing.assert_array_equal(grown.X_[:HEAD], X[:HEAD])
    np.testing.assert_array_equal(grown.X_[HEAD:], told[len(told) - (MAX_KNOWN - HEAD):])
