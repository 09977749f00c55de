"""The clients reach the daemon through a Zenoh router in client mode, as in docker/compose.yaml:
daemon (peer, subprocess) <- router (a router-mode session) <- replay/query (client mode)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import zenoh

from flexstate_clients.zenoh_args import free_port
from synth import ellipse_sequence, write_video

N_FRAMES = 30


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args],
                          capture_output=True, text=True, timeout=90)


def _router_conf(listen: str, connect: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_replay_and_query_through_a_router_in_client_mode(daemon, tmp_path: Path) -> None:
    video = write_video(tmp_path / "widen.avi", ellipse_sequence("widen", N_FRAMES, seed=811))
    router = f"tcp/127.0.0.1:{free_port()}"
    target = ["--mode", "client", "-e", router, "--prefix", daemon.prefix, "--cam", daemon.cam]
    with zenoh.open(_router_conf(router, daemon.endpoint)):
        replay = _cli("replay", str(video), "--label", "widen", *target, "--json", "--check",
                      "--connect-timeout", "20", "--quiet")
        status = _cli("query", "status", *target, "--compact")
    assert replay.returncode == 0, replay.stderr + daemon.log()[-2000:]
    report = json.loads(replay.stdout)
    assert report["sent"] == N_FRAMES and report["accounted"] is True
    assert report["beliefs_received"] == report["processed"] > 0
    assert report["sequences"][0]["final_decision"] is not None
    assert status.returncode == 0, status.stderr
    assert json.loads(status.stdout)["counters"]["received"] == N_FRAMES


def test_client_mode_without_a_router_is_exit_3(tmp_path: Path) -> None:
    video = write_video(tmp_path / "w.avi", ellipse_sequence("widen", 5, seed=1))
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    replay = _cli("replay", str(video), "--mode", "client", "-e", nowhere, "--connect-timeout", "1")
    assert replay.returncode == 3
    err = replay.stderr.strip()
    assert err.startswith(f"flexstate replay: error: cannot open a Zenoh session towards {nowhere}")
    assert len(err.splitlines()) == 1 and ".rs:" not in err
