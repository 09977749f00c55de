"""A second daemon's refusal and the per-camera log limits, on one real two-camera daemon (real processes, real Zenoh on loopback):

- a second daemon on a camera served says so in exactly one line (its whole output)
  and exits 2, naming only the camera taken among those it was asked for;
- the episode lines (``episode_start``, ``decision``) are limited per camera: camera
  cam0's flood of episode starts does not mute camera cam1's lines, which name cam1.
  (tests/integration/test_daemon_guard.py floods rejected frames and controls; this floods
  the episode path, whose limiter is another.)"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from daemon_helpers import SHAPE, DaemonProc, client_conf, start_daemon, wait_until

from flexstate_clients import wire
from flexstate_clients.wire import Keys


@pytest.fixture(scope="module")
def two_cams(tmp_path_factory: pytest.TempPathFactory, tiny_model_path: Path) -> Iterator[DaemonProc]:
    d = start_daemon(tmp_path_factory.mktemp("guard"), tiny_model_path, "--preview-hz", "0", "--cam", "cam0,cam1")
    try:
        yield d
    finally:
        d.stop()


def test_a_second_daemon_on_a_served_camera_says_one_line_and_exits_2(two_cams: DaemonProc, tmp_path: Path) -> None:
    d = two_cams
    second = start_daemon(tmp_path, d.model_path, "--connect", d.endpoint, "--preview-hz", "0",
                          "--cam", "cam9,cam1", prefix=d.prefix, wait=False)
    try:
        assert second.proc.wait(60) == 2, second.log()
    finally:
        second.stop()
    lines = [ln for ln in second.log().splitlines() if ln.strip()]
    assert len(lines) == 1, second.log()                   # its whole output: one line
    assert f"{d.prefix}/cam1: another daemon already serves it" in lines[0], lines[0]
    assert "cam9" not in lines[0] and "Traceback" not in lines[0]


def test_one_cameras_flood_of_episodes_does_not_mute_anothers_episode_lines(two_cams: DaemonProc) -> None:
    d = two_cams
    k0, k1 = Keys(d.prefix, "cam0"), Keys(d.prefix, "cam1")
    h, w = SHAPE
    sent0 = 0
    t0 = time.monotonic()
    with zenoh.open(client_conf(d.endpoint)) as s:
        ctl = dict(congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 2.5
        sent1 = False
        while time.monotonic() < t_end:
            # cam0: 20 starts every 50 ms (each closes the one before: a decision line each),
            # the episode limiter's burst (20 a second) spent early in every second.
            for _ in range(20):
                s.put(k0.episode, wire.episode_msg("start", f"a{sent0}", time.time_ns()), **ctl)
                sent0 += 1
            if not sent1 and time.monotonic() > t_end - 1.7:    # mid-flood, inside a spent second
                s.put(k1.episode, wire.episode_msg("start", "b1", time.time_ns(), "widen"), **ctl)
                for i in range(3):
                    s.put(k1.frames, np.zeros(SHAPE, np.uint8).tobytes(),
                          attachment=wire.frame_meta(i, time.time_ns(), h, w), **ctl)
                s.put(k1.episode, wire.episode_msg("end", "b1", time.time_ns(), "widen"), **ctl)
                sent1 = True
            time.sleep(0.05)

        def cam1_logged() -> bool:
            lines = d.log().splitlines()
            return all(any(f"event={name} " in ln and "episode=b1" in ln for ln in lines)
                       for name in ("episode_start", "decision"))
        wait_until(cam1_logged, timeout=10, what=f"cam1's episode lines in the log:\n{d.log()[-3000:]}")
    elapsed = time.monotonic() - t0
    lines = d.log().splitlines()
    for name in ("episode_start", "decision"):
        (line,) = [ln for ln in lines if f"event={name} " in ln and "episode=b1" in ln]
        assert "cam=cam1" in line, line                  # the line names its camera
    starts0 = [ln for ln in lines if "event=episode_start " in ln and "cam=cam0" in ln]
    # cam0's flood is limited: its burst (20) a second, the first line after a pause counting the rest.
    assert sent0 >= 100 and 1 <= len(starts0) <= 20 * (elapsed + 1), (sent0, len(starts0), elapsed)
    assert any("suppressed=" in ln for ln in starts0)
