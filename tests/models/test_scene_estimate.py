"""Estimating honestly across scenes: datasets that name their scenes, the leave-one-scene-out
estimate (pooled by hand, then end to end), and what ``train`` and ``info`` say of it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flexstate.config import FlexConfig
from flexstate.io.data import find_dataset
from flexstate.methods.flex.flexmethod import (
    FlexMethodModel,
    leave_one_scene_out,
    pool_scene_outcomes,
)
from flexstate.methods.flex.readout import velocity_features
from flexstate.methods.flex.scene import first_frames_features
from flexstate.methods.flex.silhouette import sequence_silhouettes
from flexstate.methods.stopping import clopper_pearson
from synth import MOTIONS, make_motion, write_video

FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, k=2, evidence_penalty=1.0, cv_repeats=1)


def _episodes(rng, n, darker=0):
    seqs = [make_motion(a, rng, 30) for a in MOTIONS for _ in range(n)]
    if darker:    # the same motions in a darker room
        seqs = [(s.astype(np.float32) * (1 - darker / 255)).astype(np.uint8) for s in seqs]
    return seqs, [a for a in MOTIONS for _ in range(n)]


def test_pooled_by_hand():
    """Three scenes: A fires 4 (3 right) of 5, B is refused (novel) on all 4, C fires 2 (2 right)
    of 3, D is skipped: pooled 5 right of 6 fired on 12 episodes, worst scene 0.75."""
    per = [{"scene": "A", "n": 5, "fired": 4, "right": 3, "novel_scene": 0},
           {"scene": "B", "n": 4, "fired": 0, "right": 0, "novel_scene": 4},
           {"scene": "C", "n": 3, "fired": 2, "right": 2, "novel_scene": 1},
           {"scene": "D", "n": 2, "skipped": "too few"}]
    est = pool_scene_outcomes(per)
    assert (est["n_scenes"], est["left_out"], est["n"], est["n_fired"], est["right"]) == (4, 3, 12, 6, 5)
    assert est["precision"] == pytest.approx(5 / 6) and est["fired"] == pytest.approx(0.5)
    assert est["novel_scene"] == 5 and est["worst_scene_precision"] == pytest.approx(0.75)
    assert (est["precision_low"], est["precision_high"]) == pytest.approx(clopper_pearson(5, 6))
    none = pool_scene_outcomes([{"scene": "B", "n": 4, "fired": 0, "right": 0, "novel_scene": 4}])
    assert none["precision"] is None and none["worst_scene_precision"] is None


def test_leave_one_scene_out_end_to_end():
    """Two scenes that look alike and one darker: left out, a look-alike is read by the model
    of the other one and decides; the darker one is a novel scene to the others, no decision."""
    rng = np.random.default_rng(0)
    parts = [_episodes(rng, 5), _episodes(rng, 5), _episodes(rng, 5, darker=40)]
    seqs = [s for p in parts for s in p[0]]
    labels = [lab for p in parts for lab in p[1]]
    groups = [g for g, p in zip("ABC", parts, strict=True) for _ in p[0]]
    y = np.array([MOTIONS.index(lab) for lab in labels])
    numbers = {pol: [velocity_features(sequence_silhouettes(s, pol, FLEX.mask_threshold), FLEX.lags)
                     for s in seqs] for pol in ("bright", "dark")}
    scenes = np.array([first_frames_features(s) for s in seqs])
    est = leave_one_scene_out(numbers, y, groups, scenes, FLEX, MOTIONS)
    per = {p["scene"]: p for p in est["per_scene"]}
    assert per["C"]["novel_scene"] == 10 and per["C"]["fired"] == 0
    assert per["A"]["novel_scene"] <= 1 and per["A"]["fired"] >= 6 and per["B"]["fired"] >= 6
    assert est["n"] == 30 and est["n_fired"] == sum(p["fired"] for p in per.values())
    # the model fitted on every scene says the same
    m = FlexMethodModel.fit(seqs, labels, FLEX, groups=groups)
    assert m.meta["estimates"]["scenes"]["per_scene"] == est["per_scene"]


def test_find_dataset_reads_scene_folders_and_manifest_scenes(tmp_path):
    rng = np.random.default_rng(1)
    for scene in ("lab1", "lab2"):
        for a in MOTIONS:
            write_video(tmp_path / "by_folder" / scene / a / f"{scene}.avi", make_motion(a, rng, 8))
    ds = find_dataset(tmp_path / "by_folder")
    assert ds.actions == MOTIONS and sorted(ds.scenes()) == ["lab1", "lab1", "lab2", "lab2"]
    flat = tmp_path / "flat"
    files = []
    for i, a in enumerate(MOTIONS * 2):
        write_video(flat / a / f"s{i}.avi", make_motion(a, rng, 8))
        files.append({"file": f"{a}/s{i}.avi", "scene": f"lab{i % 2}"})
    (flat / "manifest.json").write_text(json.dumps({"files": files}))
    ds = find_dataset(flat)
    assert {s.name: s.scene for s in ds.sequences} == {"s0": "lab0", "s1": "lab1", "s2": "lab0", "s3": "lab1"}
    (flat / "manifest.json").write_text(json.dumps({"files": files[:3]}))
    assert find_dataset(flat).scenes() is None          # one sequence without a scene: none used


def _flexstate(*args):
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args], capture_output=True,
                          text=True, check=True, timeout=300).stdout


def test_train_and_info_say_what_the_estimate_holds_for(tmp_path):
    rng = np.random.default_rng(2)
    for i in range(5):
        for a in MOTIONS:
            write_video(tmp_path / "one" / a / f"s{i}.avi", make_motion(a, rng, 24))
    model = tmp_path / "m.flexmodel"
    out = _flexstate("train", str(tmp_path / "one"), "-o", str(model), "--stride", "1")
    assert "the estimated precision holds for that scene only" in out
    assert "the estimated precision holds for that scene only" in _flexstate("info", str(model))
    # classify --json of the same motion in a darker room: unknown early, the final answer still
    dark = (make_motion("up", rng, 24).astype(np.float32) * 0.8).astype(np.uint8)
    same = make_motion("up", rng, 24)
    rows = [json.loads(line) for line in _flexstate(
        "classify", str(model), str(write_video(tmp_path / "dark.avi", dark)),
        str(write_video(tmp_path / "same.avi", same)), "--json").splitlines()]
    assert rows[0]["early"] == "unknown" and rows[0]["unknown_reason"] == "novel_scene"
    assert rows[0]["decision_frame"] is None and rows[0]["action"] in MOTIONS and rows[0]["novel"]
    assert rows[1]["unknown_reason"] is None and rows[1]["early"] is None
