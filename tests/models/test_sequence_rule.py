"""One rule for what a folder is, in classify as in train and replay: a folder of videos
or a dataset stays one with a preview.png beside them (``simulate --preview`` writes one)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from flexstate.io.data import find_dataset, is_sequence
from flexstate_clients.replay import find_sequences
from flexstate_service.cli import main
from synth import MOTIONS, make_motion, write_video


def test_a_preview_png_beside_the_videos_does_not_make_a_frame_folder(tmp_path, capsys):
    rng = np.random.default_rng(2)
    data = tmp_path / "sim"
    for action in MOTIONS:
        for i in range(3):
            write_video(data / action / f"s{i}.avi", make_motion(action, rng, 30))
    cv2.imwrite(str(data / "preview.png"), np.zeros((8, 8), np.uint8))      # as simulate --preview
    cv2.imwrite(str(data / "up" / "preview.png"), np.zeros((8, 8), np.uint8))
    frames = tmp_path / "frames"                                            # a real frame folder
    frames.mkdir()
    for i, f in enumerate(make_motion("up", rng, 30)):
        cv2.imwrite(str(frames / f"{i:03d}.png"), f)
    assert not is_sequence(data) and not is_sequence(data / "up") and is_sequence(frames)
    assert len(find_dataset(data).sequences) == 6 and len(find_sequences(data)) == 6

    model = tmp_path / "m.flexmodel"
    assert main(["train", str(data), "-o", str(model), "--json"]) == 0
    capsys.readouterr()
    assert main(["classify", str(model), str(data), str(data / "up"), str(frames), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    paths = [Path(r["path"]) for r in rows]
    # Before: the dataset and the action folder were each read as one frame folder of one frame.
    assert paths == sorted(data.glob("*/*.avi")) + sorted((data / "up").glob("*.avi")) + [frames]
    assert all(r["processed"] == len(range(0, 30, r["stride"])) for r in rows)
