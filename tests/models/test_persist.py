"""The model file: round-trip, and one clear error for every kind of damage."""

import msgpack
import numpy as np
import pytest

from flexstate.config import preset
from flexstate.errors import ModelFileError
from flexstate.io.persist import load_model, read_header, save_model
from flexstate.methods.paper.classify import fit_model
from synth import ACTIONS, make_sequence

CFG = preset("dynamic").replace(stride=1, n_shapemes=10, n_states=4, n_components=3,
                                features__n_keypoints=40, features__min_edge_points=40)


@pytest.fixture(scope="module")
def model_and_data():
    rng = np.random.default_rng(0)
    seqs = [make_sequence(a, rng, 40) for a in ACTIONS for _ in range(3)]
    labels = [a for a in ACTIONS for _ in range(3)]
    test = [make_sequence(a, rng, 40) for a in ACTIONS]
    return fit_model(seqs, labels, CFG, meta={"data": "synthetic"}), test


def test_round_trip_gives_identical_predictions(tmp_path, model_and_data):
    model, test = model_and_data
    path = save_model(model, tmp_path / "m.flexmodel")
    loaded = load_model(path)
    assert loaded.model_id == model.model_id
    assert loaded.config == model.config and loaded.actions == model.actions
    assert loaded.meta["data"] == "synthetic" and loaded.meta["frame_shape"] == [96, 96]
    for frames in test:
        a = model.classify_frames(frames, rng=np.random.default_rng(1))
        b = loaded.classify_frames(frames, rng=np.random.default_rng(1))
        assert a.action == b.action and np.array_equal(a.log_likelihood, b.log_likelihood)
        assert np.array_equal(a.trace, b.trace)
    assert read_header(path)["arrays"]["transmat"]["shape"] == [2, 4, 4]


def test_truncated_file_is_refused(tmp_path, model_and_data):
    path = save_model(model_and_data[0], tmp_path / "m.flexmodel")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(path)


def test_flipped_byte_is_refused(tmp_path, model_and_data):
    path = save_model(model_and_data[0], tmp_path / "m.flexmodel")
    data = bytearray(path.read_bytes())
    data[len(data) - 100] ^= 0x01        # inside the arrays
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="checksum"):
        load_model(path)


def test_foreign_and_wrong_version_files_are_refused(tmp_path, model_and_data):
    foreign = tmp_path / "foreign.flexmodel"
    foreign.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(ModelFileError, match="not a flexstate model"):
        load_model(foreign)
    other = tmp_path / "other.flexmodel"
    other.write_bytes(msgpack.packb({"hello": "world"}))
    with pytest.raises(ModelFileError, match="not a flexstate model"):
        load_model(other)
    path = save_model(model_and_data[0], tmp_path / "m.flexmodel")
    doc = msgpack.unpackb(path.read_bytes())
    doc["format_version"] = 99
    path.write_bytes(msgpack.packb(doc, use_bin_type=True))
    with pytest.raises(ModelFileError, match="version 99"):
        load_model(path)
    with pytest.raises(ModelFileError, match="cannot read"):
        load_model(tmp_path / "absent.flexmodel")


def test_consistent_checksum_but_wrong_shapes_is_refused(tmp_path, model_and_data):
    """Someone re-signs an edited body: the shape checks still catch it."""
    import hashlib

    path = save_model(model_and_data[0], tmp_path / "m.flexmodel")
    doc = msgpack.unpackb(path.read_bytes())
    body = msgpack.unpackb(doc["body"])
    body["config"]["n_states"] = 5
    doc["body"] = msgpack.packb(body, use_bin_type=True)
    doc["sha256"] = hashlib.sha256(doc["body"]).hexdigest()
    path.write_bytes(msgpack.packb(doc, use_bin_type=True))
    with pytest.raises(ModelFileError, match="shape"):
        load_model(path)


def test_no_pickle_in_the_file(tmp_path, model_and_data):
    data = save_model(model_and_data[0], tmp_path / "m.flexmodel").read_bytes()
    assert b"\x80\x04\x95" not in data[:64]    # no pickle protocol header
    assert msgpack.unpackb(data)["magic"] == "flexstate-model"
