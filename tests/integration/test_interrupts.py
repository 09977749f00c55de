"""Ctrl-C in train and replay (real processes, real SIGINT): said, not a silent exit 130;
replay's --report holds what was sent, every frame of it accounted for."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from daemon_helpers import interruptible, wait_until

from synth import ELLIPSE_ACTIONS, MOTIONS, ellipse_sequence, make_motion, write_video


def _reading(pid: int, folder: Path) -> bool:
    """The process has a file under ``folder`` open (it is past its imports, reading data)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(str(folder)):
                return True
        except OSError:
            pass
    return False


def test_ctrl_c_in_train_says_interrupted_and_writes_no_model(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    data = tmp_path / "data"
    for action in MOTIONS:
        for i in range(8):
            write_video(data / action / f"s{i:02d}.avi", make_motion(action, rng, 60))
    out = tmp_path / "m.flexmodel"
    proc = subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", "train", str(data), "-o", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=interruptible)
    wait_until(lambda: _reading(proc.pid, data) or proc.poll() is not None, 60, "train to read its videos")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    # Before: exit 130 and not a word.
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == f"flexstate train: interrupted; no model written ({out} unchanged)"
    assert "Traceback" not in err and not out.exists()


def test_ctrl_c_in_replay_says_so_and_writes_the_partial_report(daemon, tmp_path: Path) -> None:
    data = tmp_path / "data"
    for i, action in enumerate(ELLIPSE_ACTIONS * 2):
        write_video(data / action / f"s{i}.avi", ellipse_sequence(action, 200, seed=40 + i))
    report = tmp_path / "report.json"
    proc = subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", "replay", str(data),
                             "-e", daemon.endpoint, "--prefix", daemon.prefix, "--cam", daemon.cam,
                             "--rate", "200", "--report", str(report), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=interruptible)
    with daemon.session() as s:
        # Interrupted in its second sequence (each takes 1 s at 200 frames/s).
        daemon.wait_status(s, lambda st: st["counters"]["received"] >= 260, timeout=30)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and f"the partial report is in {report}" in err and "Traceback" not in err
    rep = json.loads(report.read_text())
    assert rep["interrupted"] is True
    assert 260 <= rep["sent"] < 800 and len(rep["sequences"]) == 2
    # What was sent is accounted for, and the episode cut short got its final decision.
    assert rep["sent"] == rep["processed"] + rep["decimated"] + rep["dropped"] + rep["rejected"], rep
    assert all(s["decision"] is not None for s in rep["sequences"]), rep["sequences"]
