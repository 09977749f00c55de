"""On-line learning in the core: what a model keeps of its training episodes, the
paper's count updates against an independent offline count, a new action, refits, and the
model file carrying the episodes."""

from __future__ import annotations

import numpy as np
import pytest

from flexstate.config import FlexConfig, preset
from flexstate.errors import ModelFileError
from flexstate.io.persist import load_model, model_bytes, model_from_bytes, save_model
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.paper.classify import fit_model, hard_states
from flexstate.methods.paper.features import frame_features
from flexstate.methods.paper.hmm import transition_counts, transition_matrix
from flexstate.methods.paper.shapemes import shapeme_histograms
from synth import ACTIONS, MOTIONS, make_motion, make_sequence

PAPER = preset("dynamic").replace(stride=1, n_shapemes=10, n_states=4, n_components=3,
                                  features__n_keypoints=40, features__min_edge_points=40)
FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, evidence_penalty=1.0)


@pytest.fixture(scope="module")
def paper():
    rng = np.random.default_rng(0)
    seqs = [make_sequence(a, rng, 30) for a in ACTIONS for _ in range(3)]
    new = [(make_sequence(a, rng, 30), a) for a in ACTIONS for _ in range(2)]
    return fit_model(seqs, [a for a in ACTIONS for _ in range(3)], PAPER), new


def _record(model, frames):
    """What the daemon's episode reader records of one episode, batch by batch."""
    reader = model.new_episode(None, record=True)
    for lo in range(0, len(frames), 8):
        ev, missing = reader.evidence(frames[lo:lo + 8])
        for j in range(len(missing)):
            reader.step(None if missing[j] else ev[j], lo + j)
    return reader.learning_data()


def test_paper_learning_adds_exactly_the_offline_transition_counts(paper):
    model, new = paper
    learnt = model
    for frames, label in new:
        learnt = learnt.learn(_record(learnt, frames), label)
    # Offline, independently: each episode's key points drawn as the daemon draws them
    # (a generator seeded by the model's seed per episode), SH, hard states, counts.
    want = model.counts.copy()
    for frames, label in new:
        desc, missing = frame_features(frames, model.config.features, np.random.default_rng(model.config.seed))
        states = hard_states(model.state_space, shapeme_histograms(desc, model.shapemes), missing)
        want[model.actions.index(label)] += transition_counts([states], model.n_states)
    assert np.array_equal(learnt.counts, want)
    assert not np.array_equal(want, model.counts)          # something was learnt
    np.testing.assert_array_equal(learnt.transmat, transition_matrix(want, model.config.pseudo_count))
    assert learnt.model_id != model.model_id
    assert learnt.meta["lineage"][0] == model.model_id and len(learnt.meta["lineage"]) == len(new)
    assert learnt.meta["learnt_from"] == learnt.meta["lineage"][-1]
    assert learnt.training.counts() == {a: 5 for a in ACTIONS}
    assert learnt.training.counts(online_only=True) == {a: 2 for a in ACTIONS}
    assert len(model.training) == 6                         # the model learnt from is unchanged


def test_paper_new_action_starts_from_one_episode(paper):
    model, new = paper
    frames, _ = new[0]
    learnt = model.learn(_record(model, frames), "fold")
    assert learnt.actions == (*model.actions, "fold")
    assert learnt.counts.shape == (3, model.n_states, model.n_states)
    assert learnt.counts[2].sum() > 0 and np.array_equal(learnt.counts[:2], model.counts)
    r = learnt.classify_frames(frames)
    assert set(r.posterior) == {*ACTIONS, "fold"}


def test_paper_refit_equals_an_offline_fit_on_the_kept_histograms(paper):
    from flexstate.methods.paper.classify import fit_from_histograms

    model, new = paper
    learnt = model
    for frames, label in new:
        learnt = learnt.learn(_record(learnt, frames), label)
    refit = learnt.refit()
    t = learnt.training
    offline = fit_from_histograms(t.arrays_of("sh"), t.arrays_of("missing"), t.labels(), model.config,
                                  shapemes=model.shapemes, actions=model.actions)
    assert np.array_equal(refit.counts, offline.counts) and refit.counts.sum() > model.counts.sum()
    assert refit.meta["refits"] == 1 and refit.meta["learnt_from"] == learnt.model_id


def test_a_model_file_carries_its_training_episodes(tmp_path, paper):
    model, new = paper
    learnt = model.learn(_record(model, new[0][0]), new[0][1])
    loaded = load_model(save_model(learnt, tmp_path / "m.flexmodel"))
    assert loaded.model_id == learnt.model_id
    assert loaded.training.counts() == learnt.training.counts()
    assert loaded.training.counts(online_only=True) == {new[0][1]: 1}
    for a, b in zip(loaded.training.episodes, learnt.training.episodes, strict=True):
        assert a.label == b.label and a.online == b.online
        assert np.array_equal(a.arrays["sh"], b.arrays["sh"]) and a.arrays["missing"].dtype == bool
    again = model_from_bytes(model_bytes(loaded))
    assert np.array_equal(again.counts, learnt.counts)
    with pytest.raises(ModelFileError):
        model_from_bytes(model_bytes(loaded)[:-10])


@pytest.fixture(scope="module")
def flex():
    rng = np.random.default_rng(0)
    seqs = [make_motion(a, rng, 24) for a in MOTIONS for _ in range(6)]
    new = [(make_motion(a, rng, 24), a) for a in MOTIONS for _ in range(2)]
    return FlexMethodModel.fit(seqs, [a for a in MOTIONS for _ in range(6)], FLEX), seqs, new


def test_flex_records_what_fit_takes_and_a_refit_equals_an_offline_fit(flex):
    from flexstate.methods.flex.readout import velocity_features
    from flexstate.methods.flex.silhouette import sequence_silhouettes

    model, seqs, new = flex
    learnt = model
    for frames, label in new:
        data = _record(learnt, frames)
        want = velocity_features(sequence_silhouettes(frames, model.polarity, FLEX.mask_threshold), FLEX.lags)
        np.testing.assert_array_equal(data["numbers"], want)
        learnt = learnt.learn(data, label)
        assert learnt.model_id == model.model_id        # nothing served changes before a refit
    refit = learnt.refit()
    labels = [a for a in MOTIONS for _ in range(6)] + [lab for _, lab in new]
    offline = FlexMethodModel.fit(seqs + [f for f, _ in new], labels, FLEX.replace(polarity=model.polarity))
    assert refit.model_id != model.model_id
    for name, a in offline.readout.to_arrays().items():
        np.testing.assert_array_equal(refit.readout.to_arrays()[name], a, err_msg=name)
    assert refit.rule == offline.rule
    assert refit.meta["learnt_from"] == model.model_id
    assert refit.training.counts(online_only=True) == {a: 2 for a in MOTIONS}


def test_flex_holds_a_new_action_until_it_has_two_episodes(flex):
    model, _, new = flex
    frames = new[0][0]
    one = model.learn(_record(model, frames), "spin")
    assert one.refit_actions() == model.actions
    r1 = one.refit()
    assert r1.actions == model.actions and r1.training.counts()["spin"] == 1   # kept, not fitted
    two = one.learn(_record(one, new[1][0]), "spin")
    assert two.refit_actions() == (*model.actions, "spin")
    assert two.refit().actions == (*model.actions, "spin")


def test_a_model_without_its_training_episodes_does_not_refit_from_fewer(flex):
    model, _, new = flex
    bare = FlexMethodModel(config=model.config, actions=model.actions, polarity=model.polarity,
                           readout=model.readout, rule=model.rule, meta=model.meta, training=None)
    learnt = bare
    for frames, label in new:
        learnt = learnt.learn(_record(learnt, frames), label)
    assert learnt.refit() is None      # 4 on-line episodes, the read-out was fitted on 12


def test_training_keeps_every_episode_and_the_file_carries_them(tmp_path, paper, flex):
    model, _ = paper
    assert model.training.counts() == {a: 3 for a in ACTIONS} and model.training.counts(online_only=True) == {}
    assert model.meta["fitted_episodes"] == 6
    fm = flex[0]
    loaded = load_model(save_model(fm, tmp_path / "f.flexmodel"))
    assert loaded.training.counts() == {a: 6 for a in MOTIONS}
    for a, b in zip(loaded.training.episodes, fm.training.episodes, strict=True):
        np.testing.assert_array_equal(a.arrays["numbers"], b.arrays["numbers"])
