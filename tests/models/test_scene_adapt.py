"""Adapting to a new scene on-line, through the refit gate: 4 + 4 honest outcomes told from a
darker room pass the gate and make that room a known scene (its episodes get early decisions
again, right); the same episodes told with swapped labels are refused."""

from __future__ import annotations

import numpy as np
import pytest

from flexstate.config import FlexConfig
from flexstate.learning import gate, is_suspect
from flexstate.methods.flex.flexmethod import NOVEL_SCENE, FlexMethodModel
from synth import MOTIONS, make_motion

FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, k=2, evidence_penalty=1.0)
SWAP = {"up": "down", "down": "up"}


def _episodes(rng, n, darker=0):
    seqs = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(n)]
    if darker:    # the same motions filmed in a darker room
        seqs = [(s.astype(np.float32) * (1 - darker / 255)).astype(np.uint8) for s in seqs]
    return seqs, [a for a in MOTIONS for _ in range(n)]


def _told(model, seqs, labels):
    """Each episode read as the daemon reads it (recorded), then told as the learner tells it."""
    learnt = model
    for s, lab in zip(seqs, labels, strict=True):
        reader = model.new_episode(record=True)
        ev, _ = reader.evidence(s)
        for t, e in enumerate(ev):
            reader.step(e, t)
        data = reader.learning_data()
        suspect, _, _ = is_suspect(model, data, lab)
        learnt = learnt.learn(data, lab, suspect=suspect)
    return learnt


@pytest.fixture(scope="module")
def model():
    seqs, labels = _episodes(np.random.default_rng(0), 10)
    return FlexMethodModel.fit(seqs, labels, FLEX)


def test_honest_outcomes_of_a_new_scene_pass_the_gate_and_make_it_known(model):
    rng = np.random.default_rng(11)
    told, labels = _episodes(rng, 4, darker=40)
    test, truth = _episodes(rng, 4, darker=40)
    before = [model.classify_frames(s) for s in test]
    assert all(r.unknown_reason == NOVEL_SCENE and r.decision is None for r in before)
    learnt = _told(model, told, labels)
    new = learnt.refit()
    v = gate(learnt, new)
    assert v.passed and v.n_told == 8, v
    after = [new.classify_frames(s) for s in test]
    assert sum(r.unknown_reason is None for r in after) >= 7
    fired = [(r.decision.action, t) for r, t in zip(after, truth, strict=True) if r.decision is not None]
    assert len(fired) >= 6 and sum(a == t for a, t in fired) >= len(fired) - 1


def test_swapped_outcomes_of_the_new_scene_are_refused(model):
    rng = np.random.default_rng(11)
    told, labels = _episodes(rng, 4, darker=40)
    learnt = _told(model, told, [SWAP[lab] for lab in labels])
    v = gate(learnt, learnt.refit())
    assert not v.passed, v
