"""``evaluate --method flex``'s default split lets its early rule work, and where the
training episodes are too few for one, the output says so (the real CLI, real videos)."""

from __future__ import annotations

import json

import numpy as np

from flexstate_service.cli import main
from synth import MOTIONS, make_motion, write_video

PAPER = ["--stride", "2", "-M", "24", "-K", "8", "-R", "3", "-Q", "2"]


def test_the_default_trains_on_enough_episodes_for_a_rule_and_fewer_are_explained(tmp_path, capsys) -> None:
    rng = np.random.default_rng(6)
    for action in MOTIONS:
        for i in range(9):
            write_video(tmp_path / "d" / action / f"s{i}.avi", make_motion(action, rng, 24, size=48))
    out = tmp_path / "out"
    assert main(["evaluate", str(tmp_path / "d"), "--repeats", "1", "--out", str(out), *PAPER]) == 0
    text = capsys.readouterr().out
    # Before: 6 per class, 12 episodes, under the 15 a rule at 0.90 needs: flex at 0.00 early.
    assert text.startswith("1 splits, 8 training sequences of each action in each")
    assert json.loads((out / "results.json").read_text())["train_per_class"] == 8
    assert "makes no early decisions here" not in text

    assert main(["evaluate", str(tmp_path / "d"), "--repeats", "1", "--train-per-class", "3",
                 "--out", str(out), *PAPER]) == 0
    text = capsys.readouterr().out
    assert ("flex makes no early decisions here: each split trains on 6 episodes, and a rule needs 15 "
            "(8 of each action) to show precision 0.90 out of fold") in text
