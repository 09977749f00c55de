"""The fitted pipeline, the early-decision rule and generative use."""

import numpy as np
import pytest

from flexstate.config import DecisionConfig, preset
from flexstate.methods.paper.classify import (
    EarlyDecision,
    extract_features,
    fit_from_features,
    fit_model,
)
from synth import ACTIONS, make_sequence

CFG = preset("dynamic").replace(stride=1, n_shapemes=10, n_states=4, n_components=3,
                                features__n_keypoints=40, features__min_edge_points=40)


def test_early_decision_rule():
    rule = EarlyDecision(DecisionConfig(threshold=0.8, k=3, min_frames=5), ["a", "b"])
    seq = [0.9, 0.9, 0.9, 0.5, 0.1, 0.1, 0.1, 0.1]    # P(a) per frame
    fired = [rule.update(np.array([p, 1 - p]), frame=10 * t) for t, p in enumerate(seq)]
    # frames 0-2 hold 'a' but before min_frames; the streak breaks at 3; 'b' holds 4,5,6 -> fires at 6
    assert [d is not None for d in fired] == [False] * 6 + [True, False]
    d = rule.decision
    assert (d.action, d.frame, d.action_index) == ("b", 60, 1) and d.probability == pytest.approx(0.9)
    rule.reset()
    assert rule.decision is None
    for t in range(5):
        rule.update(np.array([0.85, 0.15]), t)
    assert rule.decision.action == "a" and rule.decision.frame == 4


def test_learns_temporal_order_and_classifies_held_out():
    rng = np.random.default_rng(0)
    train = [make_sequence(a, rng, 60) for a in ACTIONS for _ in range(5)]
    labels = [a for a in ACTIONS for _ in range(5)]
    model = fit_model(train, labels, CFG.replace(n_shapemes=12, features__n_keypoints=48,
                                                 features__min_edge_points=48))
    assert model.actions == ACTIONS
    assert model.meta["frame_shape"] == [96, 96]
    correct = 0
    for a in ACTIONS:
        for _ in range(10):
            res = model.classify_frames(make_sequence(a, rng, 60), rng=rng)
            correct += res.action == a
            assert set(res.posterior) == set(ACTIONS) and sum(res.posterior.values()) == pytest.approx(1)
            assert res.trace.shape == (60, 2)
    assert correct >= 17          # of 20; chance is 10


def test_any_number_of_actions():
    rng = np.random.default_rng(1)
    seqs, labels = [], []
    for a in ACTIONS:
        for _ in range(3):
            seqs.append(make_sequence(a, rng, 40))
            labels.append(a)
    for _ in range(3):                     # a third action: the triangle throughout
        s = make_sequence("tri_to_square", rng, 80)[:40]
        seqs.append(s)
        labels.append("triangle_only")
    model = fit_model(seqs, labels, CFG)
    assert len(model.actions) == 3 and model.transmat.shape == (3, 4, 4)
    res = model.classify_frames(seqs[0], rng=rng)
    assert len(res.posterior) == 3


def test_state_sequences_use_counted_transitions_and_missing_frames_break_chains():
    rng = np.random.default_rng(2)
    seqs = [make_sequence(a, rng, 30) for a in ACTIONS for _ in range(2)]
    labels = [a for a in ACTIONS for _ in range(2)]
    feats = extract_features(seqs, CFG)
    feats[0].missing[10] = True
    model = fit_from_features(feats, labels, CFG.replace(pseudo_count=0.0))
    # 30 frames -> 29 transitions, minus 2 broken by the missing frame, in action 0's first sequence
    a0 = model.actions.index(labels[0])
    assert model.counts[a0].sum() == 29 + 27
    assert np.allclose(model.transmat.sum(-1), 1.0)


def test_generative_sampling_follows_the_action():
    rng = np.random.default_rng(3)
    seqs = [make_sequence(a, rng, 60) for a in ACTIONS for _ in range(4)]
    model = fit_model(seqs, [a for a in ACTIONS for _ in range(4)], CFG)
    states, x = model.sample(ACTIONS[1], 500, np.random.default_rng(0))
    assert states.shape == (500,) and x.shape == (500, 3)
    # Sampled emissions scored by the model prefer the action they came from (most of the time).
    log_em = model.state_space.log_emission_pca(x)
    ll = model.new_filter().trace(log_em[:60])[-1]
    assert ll[1] > ll[0]
