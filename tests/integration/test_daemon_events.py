"""The fold-event method in the real daemon: a model file of method ``events``, ``flexstate
serve`` and ``flexstate replay`` as subprocesses over a real Zenoh link, real video files.
The daemon's final decisions are ``classify``'s, it never decides early, and every frame is
accounted for."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from flexstate.io.data import read_frames
from flexstate.io.persist import load_model, save_model
from flexstate.methods.events.eventmethod import EventMethodModel
from synth import FOLD_ACTIONS, make_folds, write_video


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_replayed_folds_get_the_decisions_classify_gives(daemon_factory, tmp_path: Path) -> None:
    rng = np.random.default_rng(21)
    model = EventMethodModel.fit([make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(5)],
                                 [a for a in FOLD_ACTIONS for _ in range(5)])
    path = save_model(model, tmp_path / "events.flexmodel")
    data = tmp_path / "data"
    for a in FOLD_ACTIONS:
        write_video(data / a / f"{a}0.avi", make_folds(a, rng), 30.0)
    daemon = daemon_factory(model_path=path)
    report_path = tmp_path / "report.json"
    proc = _cli("replay", str(data), "-e", daemon.endpoint, "--prefix", daemon.prefix, "--cam", daemon.cam,
                "--report", str(report_path), "--check", "--connect-timeout", "20", "--settle", "10")
    assert proc.returncode == 0, proc.stdout + proc.stderr + daemon.log()[-3000:]
    report = json.loads(report_path.read_text())
    assert report["dropped"] == 0 and report["rejected"] == 0 and report["accounted"] is True
    assert report["processed"] == report["sent"] == report["beliefs_received"]   # stride 1: every frame
    loaded = load_model(path)
    assert report["daemon"]["model_id"] == loaded.model_id
    for s in report["sequences"]:
        want = loaded.classify_frames(read_frames(s["path"]))
        assert s["final_decision"] == want.action == s["label"], s
        assert s["decision_kind"] == "final" and s["beliefs"] == s["frames"], s
