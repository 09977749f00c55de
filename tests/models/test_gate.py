"""The gate on every refit and the kept set's bookkeeping, in the core: a refit fitted on
swapped labels is refused and one on honest outcomes passes (flex and paper), suspect
outcomes are flagged and left out of the evidence, the content key finds the same episode
told twice, the kept set is capped per action with the trained episodes always kept, and the
flags travel in the model file."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from flexstate.io.persist import model_bytes, model_from_bytes
from flexstate.learning import EpisodeData, TrainingSet, episode_key, gate, is_suspect
from synth import ellipse_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from synthetic import train_tiny_flex_model, train_tiny_model  # noqa: E402

OTHER = {"widen": "heighten", "heighten": "widen"}


@pytest.fixture(scope="module")
def models():
    return {"flex": train_tiny_flex_model(), "paper": train_tiny_model()}


def _record(model, frames):
    """What the daemon's episode reader records of one episode (at the model's stride)."""
    reader = model.new_episode(None, record=True)
    strided = frames[:: model.stride]
    for lo in range(0, len(strided), 8):
        ev, missing = reader.evidence(strided[lo:lo + 8])
        for j in range(len(missing)):
            reader.step(None if missing[j] else ev[j], (lo + j) * model.stride)
    return reader.learning_data()


def _taught(model, n: int, seed: int, swapped: bool):
    learnt, suspects = model, 0
    for k in range(n):
        action = ("widen", "heighten")[k % 2]
        data = _record(model, ellipse_sequence(action, 40, seed=seed + k))
        label = OTHER[action] if swapped else action
        suspect, answer, _ = is_suspect(model, data, label)
        suspects += suspect
        learnt = learnt.learn(data, label, suspect=suspect)
    return learnt, suspects


@pytest.mark.parametrize("method", ["flex", "paper"])
def test_a_refit_on_swapped_labels_is_refused_and_one_on_honest_labels_passes(models, method) -> None:
    model = models[method]
    n_trained = len(model.training)
    bad, suspects = _taught(model, 8, 9000, swapped=True)
    assert suspects == 8                              # the model contradicts every one with confidence
    v = gate(bad, bad.refit())
    assert not v.passed and v.candidate < v.current - 0.05, v
    assert v.n_suspect == 8 and v.n_trusted == n_trained and v.n_told == 0 and v.n == n_trained
    good, suspects = _taught(model, 8, 9100, swapped=False)
    assert suspects == 0
    v = gate(good, good.refit())
    assert v.passed and v.n_told == 8 and v.candidate >= v.current - 0.05, v
    assert v.to_dict()["reason"].startswith("candidate ")


def test_a_suspect_outcome_is_kept_but_not_counted_by_the_paper_method(models) -> None:
    model = models["paper"]
    data = _record(model, ellipse_sequence("widen", 40, seed=9200))
    suspect, answer, p = is_suspect(model, data, "heighten")
    assert suspect and answer == "widen" and p >= 0.9
    kept = model.learn(data, "heighten", suspect=True)
    np.testing.assert_array_equal(kept.counts, model.counts)
    assert kept.model_id == model.model_id
    e = kept.training.episodes[-1]
    assert e.online and e.suspect and not e.fitted
    # A label the model does not know is never suspect: it cannot tell that action apart.
    assert is_suspect(model, data, "stretch")[0] is False


def test_the_content_key_finds_the_same_episode_and_flags_travel_in_the_file(models) -> None:
    model = models["flex"]
    frames = ellipse_sequence("widen", 40, seed=9300)
    a, b = _record(model, frames), _record(model, frames)
    assert episode_key({"numbers": a["numbers"]}) == episode_key({"numbers": b["numbers"]})
    other = _record(model, ellipse_sequence("widen", 40, seed=9301))
    assert episode_key({"numbers": a["numbers"]}) != episode_key({"numbers": other["numbers"]})
    learnt = model.learn(a, "widen", suspect=True)
    assert learnt.training.episodes[-1].key == episode_key({"numbers": a["numbers"]})
    back = model_from_bytes(model_bytes(learnt))
    assert [(e.online, e.suspect, e.fitted) for e in back.training.episodes][-2:] == [
        (False, False, True), (True, True, False)]
    assert back.training.n_fitted() == len(model.training)
    refit = learnt.refit()
    assert refit.training.n_fitted() == len(learnt.training)


def test_the_kept_set_is_capped_per_action_and_trained_episodes_always_stay() -> None:
    def ep(label, i, online=True):
        return EpisodeData(label, {"x": np.full((2, 1), float(i))}, online=online)

    t = TrainingSet([ep("a", 0, False), ep("b", 1, False), *[ep("a", 10 + i) for i in range(5)],
                     ep("b", 20), ep("b", 21)])
    kept, dropped = t.capped(2)
    assert [e.arrays["x"][0, 0] for e in kept.episodes] == [0, 1, 13, 14, 20, 21]
    assert [e.arrays["x"][0, 0] for e in dropped] == [10, 11, 12]
    same, none = kept.capped(2)
    assert same is kept and none == []
