"""The validators at the edge of the wire contract: what they refuse, with which words."""

from __future__ import annotations

import pytest

from flexstate_clients import wire


def _meta(**fields) -> bytes:
    msg = {"v": 1, "seq": 0, "t_capture_ns": 1, "shape": [2, 3], "dtype": "uint8", **fields}
    return wire.pack(msg)


def test_a_good_frame_passes() -> None:
    meta = wire.check_frame_meta(wire.frame_meta(7, 2**63 - 1, 2, 3), 6)
    assert (meta["seq"], meta["t_capture_ns"], meta["shape"]) == (7, 2**63 - 1, [2, 3])


@pytest.mark.parametrize("fields, words", [
    ({"seq": 2**63}, "seq="), ({"seq": -1}, "seq="), ({"seq": True}, "seq="),
    ({"t_capture_ns": 2**63}, "t_capture_ns="), ({"t_capture_ns": 2**64 - 1}, "t_capture_ns="),
    ({"t_capture_ns": -5}, "t_capture_ns="), ({"t_capture_ns": 1.5}, "t_capture_ns="),
    ({"shape": [2]}, "shape="), ({"shape": [0, 3]}, "shape="), ({"dtype": "uint16"}, "dtype="),
])
def test_frame_metadata_out_of_range_is_refused(fields: dict, words: str) -> None:
    with pytest.raises(wire.WireError, match=words):
        wire.check_frame_meta(_meta(**fields), 6)


def test_payload_size_must_match_the_shape() -> None:
    with pytest.raises(wire.WireError, match="does not match shape"):
        wire.check_frame_meta(_meta(), 5)


@pytest.mark.parametrize("fields, words", [
    ({"t_ns": 2**63}, "t_ns="), ({"t_ns": -1}, "t_ns="), ({"t_ns": "now"}, "t_ns="),
    ({"label": ""}, "label="), ({"label": "x" * 257}, "label="), ({"label": 3}, "label="),
    ({"episode": ""}, "episode="), ({"kind": "pause"}, "kind="),
])
def test_episode_messages_out_of_range_are_refused(fields: dict, words: str) -> None:
    msg = {"v": 1, "kind": "start", "episode": "e", "t_ns": 5, **fields}
    with pytest.raises(wire.WireError, match=words):
        wire.check_episode_msg(wire.pack(msg))


def test_an_episode_message_without_time_is_accepted() -> None:
    assert wire.check_episode_msg(wire.pack({"v": 1, "kind": "end", "episode": "e"}))["episode"] == "e"
