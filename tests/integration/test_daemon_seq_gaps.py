"""``seq_gaps`` in the daemon's status: holes in a sender's numbering, counted per episode
(a publisher may restart its numbering at every start, as the README allows) and never from
a frame the daemon rejected."""

from __future__ import annotations

import time

import zenoh
from daemon_helpers import SHAPE, Collector, ellipse_sequence

from flexstate_clients import wire

BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}


def test_seq_gaps_per_episode_never_from_a_rejected_frame(daemon) -> None:
    keys = daemon.keys
    H, W = SHAPE
    frames = ellipse_sequence("widen", 40, seed=4)
    col = Collector()
    with daemon.session() as s:
        col.subscribe(s, keys)
        daemon.status(s)
        pub = s.declare_publisher(keys.frames, **BLOCK)

        def ctl(kind: str, ep: str) -> None:
            s.put(keys.episode, wire.episode_msg(kind, ep, time.time_ns(), "widen"), **BLOCK)

        def frame(seq: int, shape: tuple[int, int] = (H, W)) -> None:
            pub.put(frames[seq % 40].tobytes(), attachment=wire.frame_meta(seq, time.time_ns(), *shape))

        ctl("start", "one")
        for seq in range(0, 10):
            frame(seq)
        frame(2**63 - 1, (H * 2, W // 2))    # the same bytes, another shape: rejected
        for seq in range(20, 30):            # 10 frames lost
            frame(seq)
        ctl("end", "one")
        assert col.wait_final("one") is not None, daemon.log()[-2000:]
        ctl("start", "two")
        for seq in (*range(0, 5), *range(15, 20)):   # numbering restarted; 10 lost
            frame(seq)
        ctl("end", "two")
        assert col.wait_final("two") is not None, daemon.log()[-2000:]
        st = daemon.wait_status(s, lambda st: st["counters"]["received"] == 31 and st["counters"]["pending"] == 0)
    c = st["counters"]
    assert c["bad_reasons"] == {"shape": 1} and c["processed"] + c["decimated"] == 30, c
    assert c["seq_gaps"] == 20, c
