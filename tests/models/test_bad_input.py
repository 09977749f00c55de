"""Bad training and classify input is named, not guessed: videos cut short or damaged, too
short, unreadable or of another frame size, written here and run through the real CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from flexstate.io.data import BadSequence, read_frames
from flexstate_service.cli import main
from synth import MOTIONS, make_motion, write_video

N_FRAMES = 30


def cut(path: Path, fraction: float) -> Path:
    """Keep the first ``fraction`` of the file's bytes, as a copy cut off in transfer would."""
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])
    return path


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def good_set(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("good")
    rng = np.random.default_rng(3)
    for action in MOTIONS:
        for i in range(4):
            write_video(root / action / f"ok{i}.avi", make_motion(action, rng, N_FRAMES), 30.0)
    return root


@pytest.fixture(scope="module")
def model(good_set, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("model") / "m.flexmodel"
    assert main(["train", str(good_set), "-o", str(out), "--stride", "1", "--json"]) == 0
    return out


def test_a_cut_avi_reads_as_damaged_not_as_a_shorter_whole(tmp_path):
    frames = make_motion("up", np.random.default_rng(0), 40)
    path = cut(write_video(tmp_path / "v.avi", frames), 0.5)
    assert 0 < len(read_frames(path)) < 40            # what OpenCV gives without a word
    with pytest.raises(BadSequence) as err:
        read_frames(path, whole=True)
    assert err.value.reason == "damaged" and "holds 40 frames" in str(err.value) and str(path) in str(err.value)
    # A byte scribbled over in the middle: decoding stops there, also damaged.
    whole = write_video(tmp_path / "w.avi", frames)
    data = bytearray(whole.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 2000] = os.urandom(2000)
    whole.write_bytes(bytes(data))
    with pytest.raises(BadSequence, match="damaged|decoding stops"):
        read_frames(whole, whole=True)
    # A whole video, in every container flexstate reads, is not.
    for ext, fourcc in ((".avi", "FFV1"), (".mp4", "mp4v"), (".mkv", "FFV1")):
        p = tmp_path / f"x{ext}"
        w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*fourcc), 30, (64, 64), isColor=False)
        for f in frames:
            w.write(f)
        w.release()
        assert len(read_frames(p, whole=True)) == 40, ext


def test_train_names_each_bad_video_leaves_it_out_and_counts_it(good_set, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(good_set, data)
    rng = np.random.default_rng(9)
    cut(write_video(data / "up" / "cut.avi", make_motion("up", rng, N_FRAMES)), 0.4)
    write_video(data / "up" / "short.avi", make_motion("up", rng, 6))
    write_video(data / "down" / "big.avi", make_motion("down", rng, N_FRAMES, size=96))
    (data / "down" / "junk.mp4").write_bytes(b"not a video at all")
    mp4 = data / "down" / "cut.mp4"
    w = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 64), isColor=False)
    for f in make_motion("down", rng, N_FRAMES):
        w.write(f)
    w.release()
    cut(mp4, 0.6)

    code, out, err = run(capsys, "train", data, "-o", tmp_path / "m.flexmodel", "--stride", "1")
    assert code == 0, err
    named = {line.split(": ")[1].removeprefix("left out "): line.split(": ")[2]
             for line in err.splitlines() if " left out " in line}
    assert named == {str(data / "up" / "cut.avi"): "damaged", str(data / "up" / "short.avi"): "too_short",
                     str(data / "down" / "big.avi"): "frame_size", str(data / "down" / "junk.mp4"): "unreadable",
                     str(data / "down" / "cut.mp4"): "unreadable"}, err
    assert "frames are 96x96 (width x height) where most of this data set's are 64x64" in err
    assert "left out: 5 of 13 sequences (1 damaged, 1 frame_size, 1 too_short, 2 unreadable" in out
    assert "actions: down (4), up (4)" in out            # the counts of what was learnt from

    code, out, err = run(capsys, "train", data, "-o", tmp_path / "m.flexmodel", "--stride", "1", "--json")
    summary = json.loads(out)
    assert code == 0 and summary["counts"] == {"down": 4, "up": 4}
    assert sorted(b["reason"] for b in summary["left_out"]) == [
        "damaged", "frame_size", "too_short", "unreadable", "unreadable"]


def test_train_fails_only_when_too_few_remain(good_set, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(good_set, data)
    for i in (1, 2, 3):          # three of up's four cut in half: one left
        cut(data / "up" / f"ok{i}.avi", 0.5)
    code, out, err = run(capsys, "train", data, "-o", tmp_path / "m.flexmodel")
    assert code == 2 and "Traceback" not in err
    assert sum(line.startswith("flexstate train: left out ") for line in err.splitlines()) == 3
    assert "too few remain (down 4, up 1)" in err and "at least 2" in err
    assert not (tmp_path / "m.flexmodel").exists()


def test_classify_answers_unknown_for_a_damaged_or_short_video(model, tmp_path, capsys):
    rng = np.random.default_rng(5)
    whole = write_video(tmp_path / "whole.avi", make_motion("up", rng, N_FRAMES))
    damaged = cut(write_video(tmp_path / "damaged.avi", make_motion("up", rng, N_FRAMES)), 0.5)
    short = write_video(tmp_path / "short.avi", make_motion("up", rng, 8))
    code, out, err = run(capsys, "classify", model, whole, damaged, short, "--json")
    assert code == 0, err
    rows = {Path(r["path"]).name: r for r in map(json.loads, out.splitlines())}
    assert rows["whole.avi"]["action"] in MOTIONS and rows["whole.avi"]["reason"] is None
    assert rows["damaged.avi"]["action"] == "unknown" and rows["damaged.avi"]["reason"] == "damaged"
    assert rows["short.avi"]["action"] == "unknown" and rows["short.avi"]["reason"] == "too_short"
    assert rows["short.avi"]["posterior"] is None and rows["short.avi"]["decision_action"] is None
    assert rows["damaged.avi"]["early"] == "unknown" and rows["damaged.avi"]["unknown_reason"] == "damaged"
    assert "8 frames, under 50% of the usual 30" in rows["short.avi"]["detail"]

    code, out, err = run(capsys, "classify", model, damaged, short)
    lines = out.splitlines()
    assert code == 0 and len(lines) == 2
    assert lines[0].split()[1:3] == ["unknown", "damaged:"] and lines[1].split()[1:3] == ["unknown", "too_short:"]
    assert "0.50" not in out and "up" not in out.replace(str(tmp_path), "")


def test_classify_of_another_frame_size_is_an_error_naming_both_sizes(model, tmp_path, capsys):
    big = write_video(tmp_path / "big.avi", make_motion("up", np.random.default_rng(1), N_FRAMES, size=96))
    code, out, err = run(capsys, "classify", model, big)
    assert code == 1 and out == ""
    assert f"{big}: frames are 96x96 (width x height) where the model's training frames are 64x64" in err
    assert err.count(str(big)) == 1                   # the path once, not twice
