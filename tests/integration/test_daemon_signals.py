"""SIGTERM/SIGINT in the middle of an episode: a final decision goes out, the process exits 0
within 2 s, and the liveliness token disappears."""

from __future__ import annotations

import signal
import time

import pytest
import zenoh
from daemon_helpers import Collector, ellipse_sequence, send_sequence


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_episode_publishes_final_decision_and_exits_0(daemon, sig: int) -> None:
    keys = daemon.keys
    col = Collector()
    alive_events: list[zenoh.SampleKind] = []
    with daemon.session() as s:
        col.subscribe(s, keys)
        s.liveliness().declare_subscriber(keys.alive, lambda smp: alive_events.append(smp.kind), history=True)
        daemon.status(s)
        frames = ellipse_sequence("heighten", 24, seed=3)
        send_sequence(s, keys, frames, "cut-short", label="heighten", end=False)
        t_end = time.monotonic() + 10
        while len(col.beliefs_of("cut-short")) < 12 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert len(col.beliefs_of("cut-short")) == 12, daemon.log()[-2000:]
        t0 = time.monotonic()
        daemon.proc.send_signal(sig)
        rc = daemon.proc.wait(timeout=10)
        elapsed = time.monotonic() - t0
        final = col.wait_final("cut-short", timeout=2)
        # The token's deletion travels after the exit: wait for it rather than a fixed time.
        t_end = time.monotonic() + 5
        while alive_events[-1:] != [zenoh.SampleKind.DELETE] and time.monotonic() < t_end:
            time.sleep(0.01)

    assert rc == 0, daemon.log()[-2000:]
    assert elapsed < 2.0
    assert final is not None, daemon.log()[-2000:]
    assert final["reason"] == "shutdown" and final["n_processed"] == 12
    assert final["action"] == "heighten"
    assert alive_events[:1] == [zenoh.SampleKind.PUT] and alive_events[-1] == zenoh.SampleKind.DELETE
