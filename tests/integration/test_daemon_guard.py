"""The daemon against the network's excesses, on real processes: a flood of status queries
is answered from a snapshot at a bounded rate, a second daemon on a camera already served
refuses to start, and with several cameras each log line names its camera and one camera's
flood does not mute another's lines."""

from __future__ import annotations

import time

import numpy as np
import zenoh
from daemon_helpers import SHAPE, client_conf, free_endpoint, start_daemon, wait_until

from flexstate_clients import wire
from flexstate_clients.wire import Keys
from flexstate_service.throttle import StatusThrottle


def test_the_throttle_builds_at_most_every_interval_and_answers_at_most_max_hz() -> None:
    now = [0.0]
    built: list[float] = []

    def build() -> bytes:
        built.append(now[0])
        return f"{now[0]}".encode()

    t = StatusThrottle(build, interval_s=0.1, max_hz=50, clock=lambda: now[0])
    answers = []
    for _ in range(1000):         # 1000 queries in 1 s
        answers.append(t.answer())
        now[0] += 0.001
    assert sum(a is not None for a in answers) <= 50 + 50 + 1     # the bucket and a second's refill
    assert t.refused >= 1000 - 101 and len(built) <= 11
    now[0] += 1.0
    assert t.answer() == f"{now[0]}".encode() and t.answered == sum(a is not None for a in answers) + 1


def test_a_status_flood_is_answered_from_a_snapshot_at_a_bounded_rate(daemon_factory) -> None:
    d = daemon_factory("--status-max-hz", "20", "--status-interval-ms", "500")
    with d.session() as s:
        t0 = time.monotonic()
        pending = [s.get(d.keys.status, timeout=0.5) for _ in range(200)]
        replies = [r for h in pending for r in h if r.ok is not None]
        elapsed = time.monotonic() - t0
        uptimes = {wire.check_status(r.ok.payload.to_bytes())["uptime_s"] for r in replies}
        assert 1 <= len(replies) <= 20 + 20 * elapsed + 2, (len(replies), elapsed)
        assert len(uptimes) <= 1 + elapsed / 0.5 + 1          # built from a snapshot, not per query
        time.sleep(0.6)                      # past the snapshot interval, a token back
        st = d.status(s)
        assert st["status_queries"]["refused"] >= 200 - len(replies) - 2


def test_two_cameras_log_apart_and_a_second_daemon_on_one_refuses(daemon_factory, tmp_path) -> None:
    d = daemon_factory("--cam", "cam0,cam1")
    _second_daemon_refuses(d, tmp_path)
    k0, k1 = Keys(d.prefix, "cam0"), Keys(d.prefix, "cam1")
    h, w = SHAPE
    with zenoh.open(client_conf(d.endpoint)) as s:
        for i in range(300):              # cam0 floods wrong-sized frames and bad controls
            s.put(k0.frames, b"\x00" * 7, attachment=wire.frame_meta(i, time.time_ns(), h, w))
            s.put(k0.episode, b"\x93junk")
        time.sleep(0.3)
        s.put(k1.frames, b"\x00" * 5, attachment=wire.frame_meta(0, time.time_ns(), h, w))
        s.put(k1.episode, b"\x93junk")
        s.put(k1.episode, wire.episode_msg("start", "e1", time.time_ns()))
        s.put(k1.frames, np.zeros(SHAPE, np.uint8).tobytes(), attachment=wire.frame_meta(0, time.time_ns(), h, w))
        s.put(k1.episode, wire.episode_msg("end", "e1", time.time_ns() + 1))

        def logged() -> bool:
            log = d.log()
            return "event=decision" in log and sum("cam=cam1" in ln for ln in log.splitlines()) >= 4
        wait_until(logged, timeout=15, what=f"cam1's lines in the log:\n{d.log()[-3000:]}")
    lines = d.log().splitlines()
    for name in ("frame_rejected", "control_rejected", "episode_start", "decision"):
        assert any(f"event={name} " in ln and "cam=cam1" in ln for ln in lines), name
    rejected0 = [ln for ln in lines if "event=frame_rejected" in ln and "cam=cam0" in ln]
    assert 1 <= len(rejected0) < 50                        # cam0's flood is limited ...
    assert all("cam=" in ln for ln in lines if "event=frame_rejected" in ln or "event=control_rejected" in ln)


def _second_daemon_refuses(first, tmp_path) -> None:
    """A second daemon on a camera served (its alive token up) exits 2 with one line; one on
    another camera of the prefix serves."""
    second = start_daemon(tmp_path, first.model_path, "--connect", first.endpoint, cam="cam1",
                          prefix=first.prefix, wait=False)
    try:
        assert second.proc.wait(60) == 2
    finally:
        second.stop()
    lines = [ln for ln in second.log().splitlines() if "error" in ln]
    assert len(lines) == 1, second.log()
    assert f"{first.prefix}/cam1: another daemon already serves it" in lines[0]
    # Another camera under the same prefix is no conflict.
    third = start_daemon(tmp_path, first.model_path, "--connect", first.endpoint, cam="cam2",
                         prefix=first.prefix)
    try:
        assert third.proc.poll() is None
    finally:
        third.stop()


def test_the_endpoint_helper_is_free() -> None:
    assert free_endpoint().startswith("tcp/127.0.0.1:")
