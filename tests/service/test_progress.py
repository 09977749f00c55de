"""What train and simulate say while they work and when they end (the real CLI)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from flexstate_service.cli import main
from synth import FOLD_ACTIONS, MOTIONS, make_folds, make_motion, write_video


def test_train_says_each_long_step_even_in_a_pipe(tmp_path) -> None:
    rng = np.random.default_rng(8)
    for action in MOTIONS:
        for i in range(3):
            write_video(tmp_path / "data" / action / f"s{i}.avi", make_motion(action, rng, 30))
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "train", str(tmp_path / "data"),
                           "-o", str(tmp_path / "m.flexmodel")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    # Before: the bars are off in a pipe, and nothing at all was said until the summary.
    lines = proc.stderr.splitlines()
    assert lines[0] == "flexstate train: reading 6 sequences at stride 3"
    assert lines[1].startswith("flexstate train: silhouettes of 6 sequences, then the read-out cross-validated")
    assert lines[2] == "flexstate train: fitting the read-out (cross-validated)"


def test_a_static_model_that_reads_every_frame_says_why_its_stride_is_1(tmp_path, capsys) -> None:
    rng = np.random.default_rng(11)
    for action in FOLD_ACTIONS:
        for i in range(5):
            write_video(tmp_path / "d" / action / f"{action}{i}.avi", make_folds(action, rng), 30.0)
    assert main(["train", str(tmp_path / "d"), "-o", str(tmp_path / "m.flexmodel"), "--preset", "static"]) == 0
    out = capsys.readouterr().out
    frames = next(line for line in out.splitlines() if line.strip().startswith("frames:"))
    if "method events" in out:
        # Before: "frames: N at stride 1", where --help says the static preset is stride 5.
        assert frames.endswith("at stride 1 (the events reader reads every frame; stride 5 is the preset's "
                               "for the silhouette read-out)"), out
    else:
        assert frames.endswith("at stride 5"), out


def test_simulate_says_when_a_class_is_missing_and_how_to_ask_for_it(tmp_path, capsys) -> None:
    assert main(["simulate", "dynamic", "-n", "1", "--frames", "20", "-o", str(tmp_path / "s"), "--quiet"]) == 0
    out, err = capsys.readouterr()
    # --quiet drops the bar, not the summary.
    assert out.startswith("wrote 1 sequences (") and "frames/s" in out
    # One swing is one class: before, nothing said train would refuse this.
    said = err.strip().splitlines()[-1]
    assert (said.startswith("flexstate simulate: success 1, failure 0: ") or
            said.startswith("flexstate simulate: success 0, failure 1: ")), err
    assert "train needs at least 2 sequences of each class" in said
    assert "--per-class success=2,failure=2" in err
