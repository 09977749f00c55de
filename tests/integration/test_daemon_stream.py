"""The daemon as a subprocess on Zenoh frames: beliefs, decisions, counters, queryables,
late joiners. The test session plays the camera and the controller."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh
from daemon_helpers import Collector, ellipse_sequence, send_sequence
from zenoh import ext

from flexstate.io.persist import load_model
from flexstate_clients import wire

N_FRAMES = 40


def offline(model, frames: np.ndarray):
    """What the daemon must say about one episode: the same model over the strided frames
    with the same per-episode key-point seed."""
    return model.classify_frames(frames[:: model.config.stride], rng=np.random.default_rng(model.config.seed))


@pytest.fixture(params=[(), ("--busy-poll",)], ids=["sleeping", "busy-poll"])
def polling_daemon(request, daemon_factory):
    """The daemon waiting for frames either way (the default sleeps between polls)."""
    d = daemon_factory(*request.param)
    d.busy_poll = bool(request.param)
    return d


def test_every_sequence_gets_beliefs_and_a_right_final_decision(polling_daemon) -> None:
    daemon = polling_daemon
    model = load_model(daemon.model_path)
    stride = model.config.stride
    plan = [("ep-a", "widen", 501), ("ep-b", "heighten", 502), ("ep-c", "heighten", 503), ("ep-d", "widen", 504)]
    col = Collector()
    with daemon.session() as s:
        subs = col.subscribe(s, daemon.keys)
        daemon.status(s)  # the answer comes after our subscriber declarations were seen
        seq0s = {}
        for k, (ep, action, seed) in enumerate(plan):
            seq0s[ep] = 1000 * k + 7  # seq numbers keep increasing over the stream
            send_sequence(s, daemon.keys, ellipse_sequence(action, N_FRAMES, seed=seed), ep,
                          label=action, seq0=seq0s[ep])
            assert col.wait_final(ep) is not None, daemon.log()[-2000:]
        st = daemon.wait_status(s, lambda st: st["counters"]["pending"] == 0)
        latest = [wire.check_belief(r.ok.payload.to_bytes()) for r in s.get(daemon.keys.belief, timeout=3)
                  if r.ok is not None]
        for sub in subs:
            sub.undeclare()

    assert not col.errors
    assert st["config"]["busy_poll"] is daemon.busy_poll
    # The sender numbered its episodes 7.., 1007.., 2007.., 3007..: holes are counted per
    # episode, and no frame of one was lost (tests/integration/test_daemon_seq_gaps.py).
    assert st["counters"]["seq_gaps"] == 0
    n_proc = len(range(0, N_FRAMES, stride))
    for ep, action, seed in plan:
        frames = ellipse_sequence(action, N_FRAMES, seed=seed)
        want = offline(model, frames)
        beliefs = col.beliefs_of(ep)
        seq0 = seq0s[ep]
        # One belief per processed frame, numbered by the source's seq.
        assert [b["frame"] for b in beliefs] == [seq0 + i for i in range(0, N_FRAMES, stride)], st
        assert [b["n_processed"] for b in beliefs] == list(range(1, n_proc + 1))
        np.testing.assert_allclose([b["posterior"] for b in beliefs], want.trace, rtol=1e-9, atol=1e-12)
        final = col.final(ep)
        assert final["action"] == want.action == action == final["label"]
        assert final["reason"] == "end" and final["n_processed"] == n_proc
        assert final["first_frame"] == seq0 and final["frame"] == seq0 + (n_proc - 1) * stride
        assert final["posterior"] == pytest.approx(want.posterior, rel=1e-9, abs=1e-12)
        early = [d for d in col.decisions if d["episode"] == ep and d["kind"] == "early"]
        assert want.decision is not None and len(early) == 1
        assert early[0]["action"] == want.decision.action
        assert early[0]["frame"] - seq0 == want.decision.frame
        # The belief at and after the early decision carries it.
        fired = [b for b in beliefs if b["decision"] is not None]
        assert fired[0]["frame"] == early[0]["frame"] and fired[0]["decision"]["action"] == early[0]["action"]

    c = st["counters"]
    assert c["received"] == 4 * N_FRAMES
    assert c["processed"] == c["published"] == 4 * n_proc
    assert c["decimated"] == 4 * (N_FRAMES - n_proc)
    assert c["dropped"] == c["bad"] == c["outside_episode"] == c["control_rejected"] == 0
    assert c["episodes"] == 4 and c["decisions"] == 8
    assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                             + c["outside_episode"] + c["pending"])
    assert st["model_id"] == model.model_id and st["actions"] == list(model.actions)
    assert st["config"]["stride"] == stride and st["episode"] is None
    # The belief queryable answers with the last belief published.
    assert len(latest) == 1 and latest[0] == col.beliefs_of("ep-d")[-1]


def test_late_subscriber_gets_the_early_decision(daemon) -> None:
    keys = daemon.keys
    frames = ellipse_sequence("widen", N_FRAMES, seed=77)
    early_col = Collector()
    with daemon.session() as s:
        early_col.subscribe(s, keys)
        daemon.status(s)
        pub = s.declare_publisher(keys.frames, congestion_control=zenoh.CongestionControl.BLOCK)
        # First 30 frames: enough for the early rule (it fires around frame 10-16).
        send_sequence(s, keys, frames[:30], "late-ep", label="widen", end=False, publisher=pub)
        t_end = time.monotonic() + 10
        while not early_col.decisions and time.monotonic() < t_end:
            time.sleep(0.02)
        assert early_col.decisions and early_col.decisions[0]["kind"] == "early", daemon.log()[-2000:]

        # Now a second client joins, after the early decision was published.
        with daemon.session() as late:
            got: list[dict] = []
            adv = ext.declare_advanced_subscriber(
                late, keys.decision, lambda smp: got.append(wire.check_decision(smp.payload.to_bytes())),
                history=ext.HistoryConfig(detect_late_publishers=True, max_samples=16),
                recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True))
            queried = [wire.check_decision(r.ok.payload.to_bytes())
                       for r in late.get(keys.decision, consolidation=zenoh.ConsolidationMode.NONE, timeout=3)
                       if r.ok is not None]
            t_end = time.monotonic() + 5
            while not any(d["episode"] == "late-ep" for d in got) and time.monotonic() < t_end:
                time.sleep(0.02)
            history = [(d["episode"], d["kind"]) for d in got]
            assert ("late-ep", "early") in history
            assert [(d["episode"], d["kind"]) for d in queried] == [("late-ep", "early")]
            assert queried[0] == early_col.decisions[0]

            # The rest of the episode: the late subscriber hears the final decision live.
            send_sequence(s, keys, frames[30:], "late-ep", label="widen", seq0=30, start=False, publisher=pub)
            t_end = time.monotonic() + 10
            while not any(d["kind"] == "final" for d in got) and time.monotonic() < t_end:
                time.sleep(0.02)
            finals = [d for d in got if d["kind"] == "final"]
            assert len(finals) == 1 and finals[0]["action"] == "widen"
            assert finals[0]["n_processed"] == len(range(0, N_FRAMES, 2))
            adv.undeclare()
