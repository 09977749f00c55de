"""The model file with both methods: format 1 (the paper's, no method field) still loads, a
damaged flex file is refused in one line."""

from __future__ import annotations

import hashlib

import msgpack
import numpy as np
import pytest

from flexstate.config import FlexConfig, preset
from flexstate.errors import ModelFileError
from flexstate.io.persist import load_model, read_header, save_model
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.paper.classify import fit_model
from synth import ACTIONS, MOTIONS, make_motion, make_sequence

PAPER = preset("dynamic").replace(stride=1, n_shapemes=10, n_states=4, n_components=3,
                                  features__n_keypoints=40, features__min_edge_points=40)


def _rewrite(path, edit_body, version=None):
    """Edit a model file's body and re-sign it (so only the content checks can catch it)."""
    doc = msgpack.unpackb(path.read_bytes(), raw=False)
    body = msgpack.unpackb(doc["body"], raw=False)
    edit_body(body)
    doc["body"] = msgpack.packb(body, use_bin_type=True)
    doc["sha256"] = hashlib.sha256(doc["body"]).hexdigest()
    if version is not None:
        doc["format_version"] = version
    path.write_bytes(msgpack.packb(doc, use_bin_type=True))


@pytest.fixture(scope="module")
def paper():
    rng = np.random.default_rng(0)
    seqs = [make_sequence(a, rng, 30) for a in ACTIONS for _ in range(3)]
    return fit_model(seqs, [a for a in ACTIONS for _ in range(3)], PAPER), [make_sequence(ACTIONS[0], rng, 30)]


@pytest.fixture(scope="module")
def flex():
    rng = np.random.default_rng(0)
    seqs = [make_motion(a, rng, 24) for a in MOTIONS for _ in range(6)]
    cfg = FlexConfig(stride=1, n_folds=3, min_frames=4, evidence_penalty=1.0)
    return FlexMethodModel.fit(seqs, [a for a in MOTIONS for _ in range(6)], cfg)


def test_a_format_1_paper_file_still_loads(tmp_path, paper):
    model, test = paper
    path = save_model(model, tmp_path / "v1.flexmodel")

    def to_v1(body):                 # version 1 had no method field (and no header)
        del body["method"]
        body.pop("header", None)

    _rewrite(path, to_v1, version=1)
    h = read_header(path)
    assert h["format_version"] == 1 and h["method"] == "paper"
    loaded = load_model(path)
    assert loaded.method == "paper" and loaded.model_id == model.model_id
    a, b = model.classify_frames(test[0]), loaded.classify_frames(test[0])
    assert a.posterior == b.posterior and a.decision == b.decision and np.array_equal(a.trace, b.trace)


def test_saved_files_carry_their_method(tmp_path, paper, flex):
    assert read_header(save_model(paper[0], tmp_path / "p.flexmodel"))["method"] == "paper"
    h = read_header(save_model(flex, tmp_path / "f.flexmodel"))
    assert h["method"] == "flex" and h["format_version"] == 3 and "W" in h["arrays"]
    assert "train.numbers" in h["arrays"] and "train.lengths" in h["arrays"]


def test_a_format_2_file_without_training_episodes_still_loads(tmp_path, paper, flex):
    for model in (paper[0], flex):
        path = save_model(model, tmp_path / f"{model.method}.flexmodel")

        def to_v2(body):             # version 2 kept no training episodes
            body.pop("training")
            for k in [k for k in body["arrays"] if k.startswith("train.")]:
                del body["arrays"][k]

        _rewrite(path, to_v2, version=2)
        loaded = load_model(path)
        assert loaded.training is None and loaded.model_id == model.model_id


def test_a_flex_file_from_before_lags_loads_with_its_one_lag(tmp_path):
    """Files written before ``FlexConfig.lags`` and ``cv_repeats`` existed had velocities over
    4 frames only (32 read-out inputs) and one cross-validation: they load as lags (4,),
    cv_repeats 1, and classify as they did."""
    rng = np.random.default_rng(1)
    seqs = [make_motion(a, rng, 24) for a in MOTIONS for _ in range(6)]
    cfg = FlexConfig(stride=1, n_folds=3, min_frames=4, evidence_penalty=1.0, lags=(4,), cv_repeats=1)
    model = FlexMethodModel.fit(seqs, [a for a in MOTIONS for _ in range(6)], cfg)
    assert model.readout.mu_.shape[1] == 32
    model.scene = None      # nor did a file of then know scenes
    path = save_model(model, tmp_path / "old.flexmodel")

    def drop_lags(body):
        for field in ("lags", "cv_repeats"):
            del body["header"]["config"][field]
            del body["config"][field]

    _rewrite(path, drop_lags)
    loaded = load_model(path)
    assert loaded.config.lags == (4,) and loaded.config.cv_repeats == 1 and loaded.model_id == model.model_id
    # ... and the id the code of before `lags` gave it (its recipe, config without the fields):
    # learnt models name their parent by it.
    h = hashlib.sha256()
    h.update(b"flex\0")
    h.update(repr(sorted((k, v) for k, v in cfg.to_dict().items() if k not in ("lags", "cv_repeats"))).encode())
    h.update("\0".join(model.actions).encode())
    h.update(model.polarity.encode())
    h.update(repr((model.rule.threshold, model.rule.k, model.rule.min_frames)).encode())
    for arr in model.readout.to_arrays().values():
        h.update(np.ascontiguousarray(arr).tobytes())
    assert loaded.model_id == h.hexdigest()[:12]
    for other in (cfg.replace(lags=(4, 12)), cfg.replace(cv_repeats=5)):
        assert FlexMethodModel(config=other, actions=model.actions, polarity=model.polarity,
                               readout=model.readout, rule=model.rule).model_id != loaded.model_id
    test = make_motion(MOTIONS[0], rng, 24)
    a, b = model.classify_frames(test), loaded.classify_frames(test)
    assert a.posterior == b.posterior and np.array_equal(a.trace, b.trace)


@pytest.mark.parametrize("name, shape, match", [
    ("q", lambda s: s + [1], r"array 'q' has shape"),            # same values, wrong shape
    ("W", lambda s: [s[0] + 1] + s[1:], r"array 'W' holds"),     # fewer values than the shape
])
def test_a_flex_file_with_a_damaged_array_shape_is_refused_in_one_line(tmp_path, flex, name, shape, match):
    path = save_model(flex, tmp_path / "f.flexmodel")

    def damage(body):
        body["arrays"][name]["shape"] = shape(list(body["arrays"][name]["shape"]))

    _rewrite(path, damage)
    with pytest.raises(ModelFileError, match=match) as exc:
        load_model(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg


def test_an_unknown_method_is_refused(tmp_path, flex):
    path = save_model(flex, tmp_path / "f.flexmodel")
    _rewrite(path, lambda body: body.update(method="magic"))
    with pytest.raises(ModelFileError, match="'magic' is unknown"):
        load_model(path)


def test_a_flex_file_with_a_bad_polarity_or_non_finite_values_is_refused(tmp_path, flex):
    path = save_model(flex, tmp_path / "f.flexmodel")
    _rewrite(path, lambda body: body["header"].update(polarity="grey"))
    with pytest.raises(ModelFileError, match="polarity"):
        load_model(path)
    path = save_model(flex, tmp_path / "g.flexmodel")

    def nan(body):
        a = body["arrays"]["a"]
        v = np.frombuffer(a["data"], "<f8").copy()
        v[0] = np.nan
        a["data"] = v.tobytes()

    _rewrite(path, nan)
    with pytest.raises(ModelFileError, match="non-finite"):
        load_model(path)
