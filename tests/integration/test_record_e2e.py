"""``flexstate record`` beside the real daemon, fed by ``flexstate replay``: three processes,
a real Zenoh link on loopback. What is recorded must be the replayed videos, bit for bit,
under their labels -- a dataset the next ``replay`` and ``train`` take as they are."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from daemon_helpers import client_conf

from flexstate.io.data import find_dataset, read_frames
from flexstate_clients.record import read_recording
from synth import ellipse_sequence, write_video

N_FRAMES = 40
PLAN = [("heighten", 611), ("widen", 612), ("heighten", 613)]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "flexstate_service.cli", *args]


def _target(daemon) -> list[str]:
    return ["-e", daemon.endpoint, "--prefix", daemon.prefix, "--cam", daemon.cam]


def _wait_for_recorder(daemon, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """Until the recorder's liveliness token is seen (it is declared after its subscribers)."""
    with zenoh.open(client_conf(daemon.endpoint)) as s:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            if any(r.ok is not None for r in s.liveliness().get(daemon.keys.recorder, timeout=0.5)):
                return
            time.sleep(0.1)
    raise AssertionError("the recorder's token never appeared")


def test_record_what_replay_sends(daemon, tmp_path: Path) -> None:
    data = tmp_path / "data"
    originals = {}
    for i, (action, seed) in enumerate(PLAN):
        frames = ellipse_sequence(action, N_FRAMES, seed=seed)
        write_video(data / action / f"seq{i}.avi", frames)
        originals[f"{action}/seq{i}"] = frames
    out = tmp_path / "recorded"
    rec = subprocess.Popen(_cli("record", "-o", str(out), "--episodes", str(len(PLAN)), *_target(daemon)),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_recorder(daemon, rec)
        replay = subprocess.run(_cli("replay", str(data), *_target(daemon), "--check", "--rate", "500",
                                     "--connect-timeout", "20", "--settle", "10",
                                     "--report", str(tmp_path / "report.json")),
                                capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stdout + replay.stderr
        _, err = rec.communicate(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err
    report = json.loads((tmp_path / "report.json").read_text())

    # One video per replayed sequence, under its label, the same frames bit for bit.
    ds = find_dataset(out)
    assert ds.actions == ("heighten", "widen")
    manifest = read_recording(out)
    by_episode = {s["episode"]: s for s in manifest["sequences"]}
    assert len(by_episode) == len(PLAN)
    # Named as the replay's sources were (its starts tell the name), not by the episode ids.
    assert sorted(s["path"] for s in manifest["sequences"]) == sorted(
        f"{action}/seq{i}.avi" for i, (action, _) in enumerate(PLAN))
    for seq in report["sequences"]:
        entry = by_episode[seq["episode"]]
        assert entry["label"] == seq["label"] and entry["frames"] == N_FRAMES
        assert entry["seq_gaps"] == 0 and entry["complete"] is True
        assert entry["fps"] > 0   # its value depends on how a loaded machine bunches frames (2937/s seen)
        got = read_frames(out / entry["path"])
        name = Path(seq["path"]).parent.name + "/" + Path(seq["path"]).stem
        assert np.array_equal(got, originals[name]), name
    c = manifest["runs"][-1]["counters"]
    assert c["recorded"] == len(PLAN) * N_FRAMES == c["received"] and c["bad"] == 0
    assert f"{len(PLAN)} sequences, {len(PLAN) * N_FRAMES} frames written" in err

    # The recording replays as it is: every frame accounted for by the daemon again.
    again = subprocess.run(_cli("replay", str(out), *_target(daemon), "--check", "--connect-timeout", "20",
                                "--settle", "10"), capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_record_stops_on_a_signal_and_keeps_only_whole_episodes(daemon, tmp_path: Path, sig: int) -> None:
    from daemon_helpers import send_sequence

    out = tmp_path / "recorded"
    rec = subprocess.Popen(_cli("record", "-o", str(out), *_target(daemon)),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_recorder(daemon, rec)
        frames = ellipse_sequence("widen", 30, seed=5)
        with daemon.session() as s:
            daemon.status(s)   # the session is up and knows the subscribers before it sends
            send_sequence(s, daemon.keys, frames, "whole", label="widen")
            send_sequence(s, daemon.keys, frames, "cut", label="widen", seq0=100, end=False)
            t_end = time.monotonic() + 20
            while not (out / "widen" / "whole.avi").exists() and time.monotonic() < t_end:
                time.sleep(0.05)
        rec.send_signal(sig)
        _, err = rec.communicate(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err
    assert (out / "widen").is_dir(), err
    assert sorted(p.name for p in (out / "widen").iterdir()) == ["whole.avi"]
    assert np.array_equal(read_frames(out / "widen" / "whole.avi"), frames)
    c = json.loads((out / "recording.json").read_text())["runs"][-1]["counters"]
    assert c["recorded"] == 30 and c["discarded"] == 30
    assert "not kept" in err
