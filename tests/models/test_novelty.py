"""Novelty: a flex model says "unknown" for an action it never saw, and not for the ones it did."""

from __future__ import annotations

import numpy as np
import pytest

from flexstate.config import FlexConfig
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.method import UNKNOWN
from synth import MOTIONS, make_motion, make_novel

FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, k=2, evidence_penalty=1.0)


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    train = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(10)]
    return FlexMethodModel.fit(train, [a for a in MOTIONS for _ in range(10)], FLEX)


def _without_scene_check(model, frames):
    scene, model.scene = model.scene, None
    try:
        return model.classify_frames(frames)
    finally:
        model.scene = scene


def test_an_unseen_action_is_flagged_novel(model):
    """The read-out's own novelty (the scene check off: make_novel's bright room is a novel
    scene too, tested below and in test_scene.py)."""
    rng = np.random.default_rng(1)
    results = [_without_scene_check(model, make_novel(rng, 30)) for _ in range(8)]
    flagged = [r for r in results if r.novel]
    assert len(flagged) >= 7, f"{len(flagged)} of 8 unseen-action episodes flagged"
    for r in flagged:
        assert r.action == UNKNOWN
        assert r.final.action == UNKNOWN and r.final.reason == "novel" and r.final.action_index == -1


def test_in_a_novel_scene_the_read_outs_novelty_does_not_veto_the_final_answer(model):
    """A novel scene shifts the read-out's numbers as a whole, so its novelty fires there for
    the scene, not the motion: no early decision (novel_scene), but the final answer comes, with
    the read-out's posterior (a shifted lab's final answers held: docs/scene.md)."""
    rng = np.random.default_rng(1)
    for _ in range(4):
        frames = make_novel(rng, 30)
        assert _without_scene_check(model, frames).final.reason == "novel"   # the read-out flags it
        r = model.classify_frames(frames)
        assert r.unknown_reason == "novel_scene" and r.novel and r.decision is None
        assert r.final.reason == "final" and r.action in MOTIONS and r.final.action_index >= 0
        assert r.final.probability == pytest.approx(max(r.posterior.values()))


def test_fresh_episodes_of_the_trained_actions_are_not_flagged(model):
    rng = np.random.default_rng(2)
    results = [model.classify_frames(make_motion(a, rng, 30)) for a in MOTIONS for _ in range(10)]
    assert sum(r.novel for r in results) <= 1
    assert sum(r.action == a for r, a in zip(results, [a for a in MOTIONS for _ in range(10)], strict=True)) >= 18


def test_the_reader_flags_online_and_decides_nothing_after(model):
    """The daemon's path: novel shows in the step, no early decision on a novel episode."""
    frames = make_novel(np.random.default_rng(3), 30)
    # Its scene is novel from the first frame (a bright room, flexstate.methods.flex.scene): that flag is
    # tested in test_scene.py; here the read-out's own novelty, without the scene check.
    assert model.new_episode().evidence(frames[:1]) is not None
    scene, model.scene = model.scene, None
    try:
        reader = model.new_episode()
    finally:
        model.scene = scene
    ev, _ = reader.evidence(frames)
    steps = [reader.step(e, t) for t, e in enumerate(ev)]
    first = next((t for t, s in enumerate(steps) if s.novel), None)
    assert first is not None and first >= model.rule.min_frames - 1
    assert all(s.novel for s in steps[first:])             # once novel, novel for the episode
    assert all(s.fired is None for s in steps[first:])
    d = reader.final(29).decision
    assert d.action == UNKNOWN and d.reason == "novel" and d.frame == 29


def test_a_few_strange_frames_stop_early_decisions_but_not_the_final_answer(model):
    """A bright bar crosses in front of the camera for six frames of a known motion in the
    training scene: the read-out flags the episode (no early decision after that), but by the
    end the episode as a whole is like the training ones again (its running score below the
    threshold), so its final answer comes; an unseen action all through still ends unknown
    (above)."""
    rng = np.random.default_rng(11)
    flagged = []
    for i in range(6):
        action = MOTIONS[i % 2]
        frames = make_motion(action, rng, 30)
        bar = make_novel(rng, 30)[2:8] < 100
        frames[2:8] = np.clip(frames[2:8].astype(int) + 150 * bar, 0, 255)
        r = model.classify_frames(frames)
        assert r.unknown_reason is None                       # the scene is the training one
        if r.novel:
            flagged.append(r)
            assert r.final.reason == "final" and r.action in MOTIONS
            assert r.decision is None or r.decision.frame < 8
    assert len(flagged) >= 2, "the crossing bar should flag some episodes"
