"""``flexstate train --preset static`` serves the fold-event reader where it wins out of fold,
and only there (or the folded shape where that wins); ``info`` and ``classify`` say what it is and what it answers (real videos,
the CLI as a process)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from flexstate.io.persist import load_model
from flexstate.methods.events.events import CHOOSE_AT
from synth import FOLD_ACTIONS, make_folds, write_video


def flexstate(*args):
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def folds(tmp_path_factory):
    """6 + 6 training videos and 2 + 2 new ones, 128 x 128 at 30 frames/s."""
    root = tmp_path_factory.mktemp("folds")
    rng = np.random.default_rng(11)
    for split, n in (("train", 6), ("test", 2)):
        for a in FOLD_ACTIONS:
            for i in range(n):
                write_video(root / split / a / f"{a}_{i}.avi", make_folds(a, rng, size=128), 30.0)
    return root


def test_train_serves_the_event_reader_and_classify_answers_at_the_end(folds, tmp_path):
    model_path = tmp_path / "m.flexmodel"
    out = json.loads(flexstate("train", folds / "train", "-o", model_path, "--preset", "static", "--json").stdout)
    assert out["method"] == "events" and out["events"]["chosen"] is True
    assert out["events"]["loo_balanced_accuracy"] >= CHOOSE_AT and out["stride"] == 1
    model = load_model(model_path)
    assert model.method == "events" and model.frame_shape == (128, 128)
    info = flexstate("info", model_path).stdout
    assert "method events" in info and "final only" in info and "leave-one-out" in info
    rows = [json.loads(line) for line in
            flexstate("classify", model_path, folds / "test", "--json").stdout.splitlines()]
    assert len(rows) == 4
    assert all(r["method"] == "events" and r["decision_frame"] is None for r in rows)
    right = sum(r["action"] == r["path"].split("/")[-2] for r in rows)
    assert right >= 3
    prec = out["events"]["precision_per_action"]
    assert all(r["probability"] == pytest.approx(prec[r["action"]]) for r in rows)
    # --no-events: the silhouette read-out (or its back-off), never the event reader
    plain = json.loads(flexstate("train", folds / "train", "-o", tmp_path / "p.flexmodel", "--preset", "static",
                                 "--json", "--no-events").stdout)
    assert plain["method"] in ("flex", "paper") and plain["events"] is None


def test_train_does_not_serve_it_where_it_does_not_win(folds, tmp_path):
    """Labels that say nothing about the course (each label gets both kinds): its
    leave-one-out accuracy stays low and train keeps the silhouette read-out, saying why."""
    data = tmp_path / "mixed"
    for i, src in enumerate(sorted((folds / "train").glob("*/*.avi"))):
        dst = data / ("a", "b")[i % 2] / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.symlink_to(src)
    proc = flexstate("train", data, "-o", tmp_path / "m.flexmodel", "--preset", "static")
    assert "still-scene readers: leave-one-out balanced accuracy events" in proc.stdout
    assert "not served" in proc.stdout
    assert load_model(tmp_path / "m.flexmodel").method != "events"


def test_with_no_arm_in_view_train_serves_the_folded_shape(tmp_path):
    """Shirts that fold by themselves (no arm crosses the border): the fold events read
    nothing, the folded shape wins out of fold and is served; info names it and classify
    answers new shirts early, at a stage of the folds, and at the end with its stated precision."""
    from synth import SHIRT_ACTIONS, make_shirt_folds

    rng = np.random.default_rng(21)
    for split, n in (("train", 5), ("test", 2)):
        for a in SHIRT_ACTIONS:
            for i in range(n):
                frames = make_shirt_folds(a, rng, angle=float(rng.uniform(-20, 20)))
                write_video(tmp_path / split / a / f"{a}_{i}.avi", frames, 30.0)
    model_path = tmp_path / "s.flexmodel"
    proc = flexstate("train", tmp_path / "train", "-o", model_path, "--preset", "static")
    assert "serving the folded-shape reader" in proc.stdout, proc.stdout
    model = load_model(model_path)
    assert model.method == "events" and model.reader == "shape"
    est = model.meta["estimates"]
    assert est["candidates"]["shape"] > est["candidates"]["events"]
    assert "the folded shape" in flexstate("info", model_path).stdout
    rows = [json.loads(line) for line in
            flexstate("classify", model_path, tmp_path / "test", "--json").stdout.splitlines()]
    assert len(rows) == 4
    # Early decisions at a stage of the folds, each stating that stage's precision out of fold.
    stated = {round(p, 3) for by in est["early_by_stage"].values() for p in by.values()}
    early = [r for r in rows if r["decision_frame"] is not None]
    assert early and all(r["decision_frame"] < r["processed"] - 1 for r in early)
    assert all(round(r["decision_probability"], 3) in stated and r["decision_probability"] >= 0.8 for r in early)
    assert sum(r["decision_action"] == r["path"].split("/")[-2] for r in early) >= len(early) - 1
    assert sum(r["action"] == r["path"].split("/")[-2] for r in rows) >= 3
    assert all(r["probability"] == pytest.approx(est["precision_per_action"][r["action"]], abs=1e-4) for r in rows)
