"""Structured log lines and the rate limiter."""

from __future__ import annotations

import json
import logging

from flexstate_service.logs import RateLimitedLog, event, setup_logging


def test_kv_and_json_lines(capsys) -> None:
    setup_logging("info", "kv")
    event(logging.INFO, "episode_start", episode="a b", n=3, label=None)
    event(logging.DEBUG, "hidden")
    line = capsys.readouterr().err.strip()
    assert "event=episode_start" in line and 'episode="a b"' in line and "n=3" in line
    assert "hidden" not in line
    setup_logging("debug", "json")
    event(logging.WARNING, "frame_rejected", reason="shape", shape=[1, 2])
    doc = json.loads(capsys.readouterr().err.strip())
    assert doc["event"] == "frame_rejected" and doc["level"] == "warning" and doc["shape"] == [1, 2]


def test_rate_limited_log_counts_what_it_suppresses(capsys) -> None:
    setup_logging("info", "kv")
    rl = RateLimitedLog(burst=3, interval_s=3600)
    for i in range(100):
        rl(logging.WARNING, "frame_rejected", "shape", i=i)
    rl(logging.WARNING, "frame_rejected", "seq", i=0)  # another kind has its own budget
    lines = capsys.readouterr().err.strip().splitlines()
    assert [ln.split(" i=")[1] for ln in lines if "kind=shape" in ln] == ["0", "1", "2"]
    assert sum("kind=seq" in ln for ln in lines) == 1
    rl.interval_s = 0.0   # the window has passed: the next line says how many were dropped
    rl(logging.WARNING, "frame_rejected", "shape", i=100)
    assert "suppressed=97" in capsys.readouterr().err


def test_each_camera_has_its_own_budget_and_its_lines_name_it(capsys) -> None:
    # Camera a's flood muted camera b's lines when the budget was per kind only.
    setup_logging("info", "kv")
    rl = RateLimitedLog(burst=3, interval_s=3600)
    for i in range(100):
        rl(logging.WARNING, "frame_rejected", "size", i=i, cam="a")
    rl(logging.WARNING, "frame_rejected", "size", i=0, cam="b")
    rl(logging.WARNING, "frame_rejected", "size", i=1, cam=None)     # no camera: no cam field
    lines = capsys.readouterr().err.strip().splitlines()
    assert sum("cam=a" in ln for ln in lines) == 3
    assert [ln for ln in lines if "cam=b" in ln] and "i=0" in [ln for ln in lines if "cam=b" in ln][0]
    assert any("i=1" in ln and "cam=" not in ln for ln in lines)
