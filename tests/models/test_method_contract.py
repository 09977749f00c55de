"""One contract suite over every method and estimator (as river's ``checks/``): what the
daemon, ``classify``, ``evaluate`` and the model file rely on, checked the same way for all.

Methods: ``paper`` (classify.fit_model on tests/synth.py shapes), ``flex``
(FlexMethodModel.fit on tests/synth.py moving squares), both with tiny configs, and ``events``
(EventMethodModel.fit on tests/synth.py fold scenes).
Estimators: ShapemeCodebook, StateSpace, TimeReadout.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from flexstate.config import FlexConfig, preset
from flexstate.errors import DatasetError
from flexstate.io.persist import load_model, read_header, save_model
from flexstate.methods.events.eventmethod import EventMethodModel
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.flex.readout import TimeReadout
from flexstate.methods.method import (
    METHODS,
    EpisodeReader,
    LearningEpisodeReader,
    LearningMethod,
    Method,
    registry,
    run_episode,
)
from flexstate.methods.paper.classify import fit_model
from flexstate.methods.paper.shapemes import ShapemeCodebook
from flexstate.methods.paper.states import StateSpace
from synth import (
    ACTIONS,
    FOLD_ACTIONS,
    MOTIONS,
    SHIRT_ACTIONS,
    make_folds,
    make_motion,
    make_sequence,
    make_shirt_folds,
)

PAPER = preset("dynamic").replace(stride=1, n_shapemes=10, n_states=4, n_components=3,
                                  features__n_keypoints=40, features__min_edge_points=40)
# evidence_penalty 1: the default (6 x 0.5 log N nats) is about all a time can gain with N = 20.
FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, k=2, evidence_penalty=1.0)


def _paper_data(seed: int):
    rng = np.random.default_rng(seed)
    train = [make_sequence(a, rng, 40) for a in ACTIONS for _ in range(4)]
    labels = [a for a in ACTIONS for _ in range(4)]
    test = [make_sequence(a, rng, 40) for a in ACTIONS for _ in range(2)]
    return train, labels, test


def _flex_data(seed: int):
    rng = np.random.default_rng(seed)
    train = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(10)]
    labels = [a for a in MOTIONS for _ in range(10)]
    test = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(2)]
    return train, labels, test


def _events_data(seed: int):
    rng = np.random.default_rng(seed)
    train = [make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(6)]
    labels = [a for a in FOLD_ACTIONS for _ in range(6)]
    test = [make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(2)]
    return train, labels, test


def _shirt_data(seed: int):
    rng = np.random.default_rng(seed)
    train = [make_shirt_folds(a, rng) for a in SHIRT_ACTIONS for _ in range(4)]
    labels = [a for a in SHIRT_ACTIONS for _ in range(4)]
    test = [make_shirt_folds(a, rng) for a in SHIRT_ACTIONS for _ in range(2)]
    return train, labels, test


# A registered method under each of its forms (the still-scene method with either reader).
SPECS = {
    "paper": (_paper_data, lambda seqs, labels: fit_model(seqs, labels, PAPER)),
    "flex": (_flex_data, lambda seqs, labels: FlexMethodModel.fit(seqs, labels, FLEX)),
    "events": (_events_data, lambda seqs, labels: EventMethodModel.fit(seqs, labels)),
    "events:shape": (_shirt_data, lambda seqs, labels: EventMethodModel.fit(seqs, labels, reader="shape")),
}
_CACHE: dict[str, tuple] = {}


def test_the_suite_covers_every_registered_method():
    assert {name.split(":")[0] for name in SPECS} == set(registry())


@pytest.fixture(params=sorted(SPECS), scope="module")
def fitted(request):
    """(name, model, train, labels, test, fit) per method, fitted once per module."""
    name = request.param
    if name not in _CACHE:
        make, fit = SPECS[name]
        train, labels, test = make(0)
        _CACHE[name] = (name, fit(train, labels), train, labels, test, fit)
    return _CACHE[name]


def _same(a, b):
    """Two ClassifyResults give the same answers."""
    assert a.action == b.action
    assert a.posterior == b.posterior
    assert np.array_equal(a.trace, b.trace)
    assert np.array_equal(a.log_likelihood, b.log_likelihood)
    assert a.decision == b.decision and a.final == b.final and a.novel == b.novel


def _close_decision(a, b):
    assert (a is None) == (b is None)
    if a is not None:
        assert (a.action_index, a.action, a.frame, a.reason) == (b.action_index, b.action, b.frame, b.reason)
        assert a.probability == pytest.approx(b.probability, abs=1e-12)


# -- methods ------------------------------------------------------------------------------
def test_is_a_method_with_an_episode_reader(fitted):
    name, model, train, labels, test, _ = fitted
    assert isinstance(model, Method) and model.method == name.split(":")[0]
    assert METHODS[model.method] is type(model)
    # the learning half: what the daemon's learner, the gate and the model file use
    assert isinstance(model, LearningMethod)
    assert isinstance(model.new_episode(record=True), LearningEpisodeReader)
    assert set(model.refit_actions()) <= set(model.actions) | set(labels)
    assert model.actions == tuple(sorted(set(labels)))
    assert model.frame_shape == train[0].shape[1:] and model.stride == 1 and model.seed == 0
    assert isinstance(model.model_id, str) and len(model.model_id) == 12
    assert isinstance(model.new_episode(), EpisodeReader)


def test_fit_does_not_mutate_inputs_and_is_deterministic(fitted):
    name, model, train, labels, test, fit = fitted
    train_copy, labels_copy = copy.deepcopy(train), list(labels)
    again = fit(train_copy, labels_copy)
    assert all(np.array_equal(a, b) for a, b in zip(train, train_copy, strict=True))
    assert labels_copy == labels
    assert again.model_id == model.model_id
    for frames in test:
        _same(model.classify_frames(frames), again.classify_frames(frames))


def test_classify_does_not_mutate_frames(fitted):
    _, model, _, _, test, _ = fitted
    frames = test[0].copy()
    model.classify_frames(frames)
    assert np.array_equal(frames, test[0])


def test_classifies_held_out_sequences_better_than_chance(fitted):
    """Not a contract as such, but without it the equalities below could compare nothing."""
    name, model, _, labels, test, _ = fitted
    truth = [a for a in sorted(set(labels)) for _ in range(2)]
    results = [model.classify_frames(f) for f in test]
    assert sum(r.action == a for r, a in zip(results, truth, strict=True)) >= 3
    assert all(sum(r.posterior.values()) == pytest.approx(1) for r in results)
    assert all(r.final is not None and r.final.reason in ("final", "novel") for r in results)


def test_save_load_gives_the_same_answers(fitted, tmp_path):
    name, model, _, _, test, _ = fitted
    path = save_model(model, tmp_path / f"{name}.flexmodel")
    assert read_header(path)["method"] == model.method
    loaded = load_model(path)
    assert type(loaded) is type(model) and loaded.model_id == model.model_id
    assert loaded.actions == model.actions and loaded.frame_shape == model.frame_shape
    for frames in test:
        _same(model.classify_frames(frames), loaded.classify_frames(frames))


def test_classify_frames_is_the_daemons_path_frame_by_frame(fitted):
    """classify_frames == a fresh episode reader fed one frame at a time (the daemon)."""
    _, model, _, _, test, _ = fitted
    for frames in test:
        ref = model.classify_frames(frames)
        numbers = np.arange(len(frames)) * model.stride
        reader = model.new_episode()
        posts, fired = [], []
        for t in range(len(frames)):
            ev, missing = reader.evidence(frames[t:t + 1])
            step = reader.step(None if missing[0] else ev[0], int(numbers[t]))
            posts.append(step.posterior)
            if step.fired is not None:
                fired.append(step.fired)
        end = reader.final(int(numbers[-1]))
        final = end.decision
        np.testing.assert_allclose(end.belief.posterior, list(ref.posterior.values()), rtol=0, atol=1e-12)
        # batches of one frame vs of 64: the same numbers up to the last bits of a matmul
        np.testing.assert_allclose(np.array(posts), ref.trace, rtol=0, atol=1e-12)
        _close_decision(final, ref.final)
        _close_decision(reader.decision, ref.decision)
        assert len(fired) == (ref.decision is not None)
        if fired:
            _close_decision(fired[0], ref.decision)
        # and run_episode on a new reader (batches of 64) is exactly classify_frames
        _same(run_episode(model.new_episode(), frames, numbers, model.actions), ref)


def test_an_answer_does_not_depend_on_what_was_classified_before(fitted):
    _, model, _, _, test, _ = fitted
    alone = model.classify_frames(test[-1])
    for frames in test[:-1]:
        model.classify_frames(frames)
    _same(model.classify_frames(test[-1]), alone)
    # nor on a reader left half-way through another episode
    other = model.new_episode()
    ev, _ = other.evidence(test[0][:5])
    other.step(ev[0], 0)
    _same(model.classify_frames(test[-1]), alone)


def test_some_early_decisions_fire(fitted):
    """The decision equalities above are only worth something if decisions fire. The fold
    events never decide early (their numbers need the whole course): the final decision
    carries the answer's precision out of fold, and the belief is 1/A until then; the folded
    shape decides at a stage of the folds, its belief then the decision's probability."""
    name, model, _, _, test, _ = fitted
    results = [model.classify_frames(f) for f in test]
    if model.method == "events":
        assert all(r.final.probability == model.readout.precision_[r.final.action_index] for r in results)
        assert all(max(r.posterior.values()) > 0.5 for r in results)
        if model.reader == "events":
            assert all(r.decision is None for r in results)
            assert all(np.all(r.trace == 0.5) for r in results)
            return
        for r in results:
            if r.decision is not None:
                t = int(np.searchsorted(r.frame_numbers, r.decision.frame))
                assert np.all(r.trace[:t] == 0.5) and r.trace[t, r.decision.action_index] == r.decision.probability
    assert any(r.decision is not None for r in results)


@pytest.mark.parametrize("bad, match", [
    (lambda f: f.astype(np.float32), "dtype float32"),
    (lambda f: f[0], r"shape \(\d+, \d+\)"),
    (lambda f: f[:, :32, :48], "frames are 48x32"),
])
def test_frames_are_checked_at_the_door(fitted, bad, match):
    _, model, _, _, test, _ = fitted
    with pytest.raises(DatasetError, match=match) as exc:
        model.classify_frames(bad(test[0]))
    if "48x32" in match:
        h, w = model.frame_shape
        assert f"{w}x{h}" in str(exc.value)


# -- estimators ---------------------------------------------------------------------------
def _sh_data(seed):
    rng = np.random.default_rng(seed)
    return (rng.random((300, 12)) ** 3,)


def _readout_data(seed):
    rng = np.random.default_rng(seed)
    y = np.arange(16) % 2
    seqs = [rng.normal(0, 1, (20, 3)) + (t := np.arange(20)[:, None] / 20) * (2 * yi - 1) for yi in y]
    del t
    return seqs, y


ESTIMATORS = {
    "ShapemeCodebook": (lambda: ShapemeCodebook(n_shapemes=6, seed=3), _sh_data, lambda e: [e.shapemes_]),
    "StateSpace": (lambda: StateSpace(n_components=3, n_states=4, seed=3), _sh_data,
                   lambda e: [e.pca_mean_, e.pca_components_, e.weights_, e.means_, e.covariances_]),
    "TimeReadout": (lambda: TimeReadout(n_actions=2, n_folds=3, seed=3), _readout_data,
                    lambda e: list(e.to_arrays().values())),
}


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_estimator_contract(name):
    make, data, params = ESTIMATORS[name]
    args = data(0)
    saved = copy.deepcopy(args)
    est = make()
    assert est.fit(*args) is est
    for a, b in zip(args, saved, strict=True):       # inputs not mutated
        if isinstance(a, list):
            assert all(np.array_equal(u, v) for u, v in zip(a, b, strict=True))
        else:
            assert np.array_equal(a, b)
    again = make().fit(*copy.deepcopy(args))          # same seed, same result
    for u, v in zip(params(est), params(again), strict=True):
        assert np.array_equal(u, v)
    assert all(np.all(np.isfinite(p)) for p in params(est))


def test_time_readout_arrays_round_trip():
    seqs, y = _readout_data(1)
    r = TimeReadout(n_actions=2, n_folds=3).fit(seqs, y)
    back = TimeReadout.from_arrays({k: v.copy() for k, v in r.to_arrays().items()}, 2)
    s1, s2 = r.new_state(), back.new_state()
    for x in seqs[0]:
        p1, n1 = r.step(s1, x)
        p2, n2 = back.step(s2, x)
        assert np.array_equal(p1, p2) and n1 == n2


def test_state_space_arrays_round_trip():
    (sh,) = _sh_data(2)
    ss = StateSpace(n_components=3, n_states=4).fit(sh)
    back = StateSpace().set_params_from_arrays(ss.pca_mean_, ss.pca_components_, ss.weights_,
                                               ss.means_, ss.covariances_)
    assert np.array_equal(ss.log_emission(sh), back.log_emission(sh))


def test_an_overlay_if_any_is_within_bounds_and_does_not_change_the_answers(fitted):
    """The optional ``overlay(frame)`` of an episode reader (the live view's mask): asking it
    between steps, as the daemon's preview thread does, changes nothing the reader answers."""
    from flexstate.methods.method import MAX_OVERLAY_LAYERS, MAX_OVERLAY_SIDE, episode_overlay

    name, model, _, _, test, _ = fitted
    frames = test[0]
    ref = model.classify_frames(frames)
    reader = model.new_episode()
    posts, shown = [], 0
    for t in range(len(frames)):
        ev, missing = reader.evidence(frames[t:t + 1])
        masks = episode_overlay(reader, frames[t])
        if masks is not None:
            shown += 1
            assert 0 < len(masks) <= MAX_OVERLAY_LAYERS
            assert all(m.dtype == bool and m.ndim == 2 and max(m.shape) <= MAX_OVERLAY_SIDE for m in masks.values())
        posts.append(reader.step(None if missing[0] else ev[0], t * model.stride).posterior)
    np.testing.assert_allclose(np.array(posts), ref.trace, rtol=0, atol=1e-12)
    assert shown == (len(frames) - 1 if name == "flex" else 0)   # flex: from its first step on; paper: none
