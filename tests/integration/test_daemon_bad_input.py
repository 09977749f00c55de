"""Bad input never kills the daemon: each kind is counted, and the next good episode is still
decided right (and exactly as the model decides it offline)."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import zenoh
from daemon_helpers import SHAPE, Collector, ellipse_sequence, send_sequence

from flexstate.io.persist import load_model
from flexstate_clients import wire

BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}


def test_bad_frames_and_control_messages_are_counted_and_survived(daemon) -> None:
    keys = daemon.keys
    H, W = SHAPE
    model = load_model(daemon.model_path)
    good = ellipse_sequence("widen", 40, seed=9)
    col = Collector()
    with daemon.session() as s:
        col.subscribe(s, keys)
        daemon.status(s)
        pub = s.declare_publisher(keys.frames, **BLOCK)

        def ctl(kind: str, ep: str, label: str | None = None) -> None:
            s.put(keys.episode, wire.episode_msg(kind, ep, time.time_ns(), label), **BLOCK)

        def frame(seq: int, img: np.ndarray) -> None:
            pub.put(img.tobytes(), attachment=wire.frame_meta(seq, time.time_ns(), *img.shape))

        # Outside any episode: counted, not scored.
        for i in range(3):
            frame(i, good[i])
        # Control messages that make no sense.
        ctl("end", "never-started")
        s.put(keys.episode, b"\xc1\xc1 not msgpack", **BLOCK)
        s.put(keys.episode, wire.pack({"v": 1, "kind": "pause", "episode": "x", "t_ns": 0}), **BLOCK)

        start = wire.episode_msg("start", "bad-ep", time.time_ns(), "widen")
        s.put(keys.episode, start, **BLOCK)
        s.put(keys.episode, start, **BLOCK)                   # the same start again: duplicate
        frame(10, np.zeros((H // 2, W // 2), np.uint8))       # no frame of this camera (size)
        pub.put(b"\0" * 100, attachment=wire.frame_meta(11, time.time_ns(), H, W))  # size mismatch
        pub.put(b"\0" * (H * W), attachment=wire.pack(       # wrong dtype
            {"v": 1, "seq": 12, "t_capture_ns": time.time_ns(), "shape": [H, W], "dtype": "uint16"}))
        pub.put(b"", attachment=wire.frame_meta(13, time.time_ns(), H, W))          # empty payload
        pub.put(good[0].tobytes())                                                  # no metadata
        pub.put(good[0].tobytes(), attachment=b"\xff\x00garbage")                   # undecodable
        pub.put(good[0].tobytes(), attachment=msgpack.packb({"v": 2, "seq": 14}))   # foreign version
        for i in range(6):                                    # all black: missing evidence
            frame(20 + i, np.zeros((H, W), np.uint8))
        frame(25, good[0])                                    # duplicate seq
        frame(21, good[0])                                    # out of order
        for i in range(20):
            frame(26 + i, good[i])
        ctl("end", "someone-else")                            # unknown episode id
        ctl("end", "bad-ep", "widen")
        assert col.wait_final("bad-ep") is not None, daemon.log()[-3000:]

        # A start while another episode is open supersedes it.
        ctl("start", "sup-1")
        for i in range(8):
            frame(100 + i, good[i])
        ctl("start", "sup-2")
        ctl("end", "sup-2")
        assert col.wait_final("sup-2") is not None

        # And now a good episode, decided right.
        clean = ellipse_sequence("heighten", 40, seed=31)
        send_sequence(s, keys, clean, "good-ep", label="heighten", seq0=0, publisher=pub)
        final = col.wait_final("good-ep")
        st = daemon.wait_status(s, lambda st: st["counters"]["pending"] == 0)
        assert daemon.proc.poll() is None

    assert not col.errors
    c = st["counters"]
    assert c["outside_episode"] == 3
    assert c["bad_reasons"] == {"size": 2, "wire": 4, "empty": 1, "seq": 2}
    assert c["bad"] == 9
    assert c["control_rejected"] == 5  # never-started, garbage, kind=pause, duplicate start, someone-else
    assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                             + c["outside_episode"] + c["pending"])
    assert c["received"] == 3 + 7 + 6 + 2 + 20 + 8 + 40
    assert c["dropped"] == 0 and c["pending"] == 0

    bad_beliefs = col.beliefs_of("bad-ep")
    # Stride 2 from the episode's first accepted frame (seq 20): 20, 22, 24, then 26, 28, ...
    assert [b["frame"] for b in bad_beliefs] == [20, 22, 24] + list(range(26, 46, 2))
    assert [b["missing"] for b in bad_beliefs[:3]] == [True, True, True]
    assert not any(b["missing"] for b in bad_beliefs[3:])
    assert col.final("bad-ep")["reason"] == "end"

    sup1 = col.final("sup-1")
    assert sup1["reason"] == "superseded" and sup1["n_processed"] == 4
    sup2 = col.final("sup-2")
    assert sup2["n_processed"] == 0 and sup2["action"] is None

    want = model.classify_frames(clean[::2], rng=np.random.default_rng(model.config.seed))
    assert final is not None and final["action"] == want.action == "heighten"
    assert final["posterior"] == pytest.approx(want.posterior, rel=1e-9, abs=1e-12)
    assert final["n_processed"] == 20


def test_numbers_beyond_64_bits_are_rejected_not_fatal(daemon) -> None:
    """msgpack carries integers up to 2**64 - 1; the daemon's ring holds int64."""
    keys = daemon.keys
    H, W = SHAPE
    good = ellipse_sequence("widen", 30, seed=12)
    col = Collector()
    with daemon.session() as s:
        col.subscribe(s, keys)
        daemon.status(s)
        pub = s.declare_publisher(keys.frames, **BLOCK)
        s.put(keys.episode, wire.episode_msg("start", "big", time.time_ns(), "widen"), **BLOCK)
        for seq, t in ((2**63, time.time_ns()), (0, 2**63), (1, 2**64 - 1)):
            pub.put(good[0].tobytes(), attachment=wire.pack(
                {"v": 1, "seq": seq, "t_capture_ns": t, "shape": [H, W], "dtype": "uint8"}))
        send_sequence(s, keys, good, "big", seq0=10, start=False, publisher=pub)
        final = col.wait_final("big")
        st = daemon.status(s)
    assert daemon.proc.poll() is None, daemon.log()[-3000:]
    assert final is not None and final["n_processed"] == len(range(0, len(good), st["config"]["stride"]))
    assert st["counters"]["bad"] == 3, st["counters"]
