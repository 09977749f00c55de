"""The flex method's back-off to the paper's HMM (flexstate.methods.flex.backoff): when it happens, what is
served then (the paper's model, final decisions only), and that it survives the model file."""

import json
import subprocess
import sys

import numpy as np
import pytest

from flexstate.config import FlexConfig, preset
from flexstate.io.persist import load_model, save_model
from flexstate.methods.flex.backoff import BACKOFF_REASON, carries_nothing, final_only
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.paper.classify import fit_model
from synth import ACTIONS, MOTIONS, make_motion, make_sequence, write_video

PAPER = preset("dynamic").replace(stride=1, n_shapemes=12, n_states=4, n_components=3,
                                  features__n_keypoints=48, features__min_edge_points=48)


@pytest.fixture(scope="module")
def paper():
    rng = np.random.default_rng(0)
    train = [make_sequence(a, rng, 60) for a in ACTIONS for _ in range(5)]
    return fit_model(train, [a for a in ACTIONS for _ in range(5)], PAPER), rng


def test_final_only_keeps_the_answer_and_never_decides_early(paper, tmp_path):
    model, rng = paper
    off = final_only(model, BACKOFF_REASON)
    seqs = [make_sequence(a, rng, 60) for a in ACTIONS for _ in range(4)]
    early = 0
    for s in seqs:
        a, b = model.classify_frames(s), off.classify_frames(s)
        early += a.decision is not None
        assert b.decision is None                                  # the final answer only
        assert b.action == a.action and np.allclose(b.trace, a.trace)
    assert early > 0            # the paper's own rule does fire on these: the switch is what stops it
    assert model.config.decision.min_frames == 10 and "backoff" not in model.meta   # unchanged
    path = save_model(off, tmp_path / "off.flexmodel")
    back = load_model(path)
    assert back.method == "paper" and back.meta["backoff"] == BACKOFF_REASON
    assert back.model_id == off.model_id != model.model_id
    assert all(back.classify_frames(s).decision is None for s in seqs[:2])


def _motions(n_per_label, rng):
    return [make_motion(m, rng, 24) for m in MOTIONS for _ in range(n_per_label)]


def test_carries_nothing_tells_evidence_from_none():
    rng = np.random.default_rng(1)
    cfg = FlexConfig(stride=1, min_frames=4, n_folds=3)
    seqs = _motions(6, rng)
    told = [m for m in MOTIONS for _ in range(6)]
    assert not carries_nothing(FlexMethodModel.fit(seqs, told, cfg))
    # Labels that say nothing about the frames: up and down in each, alternating.
    shuffled = [("a", "b")[i % 2] for i in range(len(seqs))]
    assert carries_nothing(FlexMethodModel.fit(seqs, shuffled, cfg))


def flexstate(*args):
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    return proc


def test_train_keeps_flex_where_the_paper_cannot_be_fitted(tmp_path):
    """Frames with too few edges for the paper's key points: no back-off, and train says why."""
    rng = np.random.default_rng(3)
    data = tmp_path / "data"
    for i, frames in enumerate(_motions(6, rng)):      # 64 x 64 squares: < 128 edge points
        write_video(data / ("a", "b")[i % 2] / f"seq{i:02d}.avi", frames, 30.0)
    out = flexstate("train", data, "-o", tmp_path / "m.flexmodel", "--stride", "1")
    assert "back-off: not possible" in out.stdout and "edge points" in out.stdout
    model = load_model(tmp_path / "m.flexmodel")
    assert model.method == "flex"
    # 12 training episodes cannot show an early rule's precision of 0.9 (it takes 15): train
    # and info say so instead of a rule's estimate, and the model decides at the end only.
    why = ("a rule needs at least 15 cross-validated decisions to show precision 0.90, and there are 12 "
           "training episodes; train on 15 or more, or lower --target-precision to 0.88")
    assert why in out.stdout and model.rule.threshold > 1
    assert why in flexstate("info", tmp_path / "m.flexmodel").stdout


def test_train_backs_off_where_the_silhouettes_carry_nothing(tmp_path):
    """Through the CLI: labels that say nothing about the frames give the paper's model, final
    decisions only; ``--no-backoff`` keeps the flex read-out; ``info`` says which."""
    rng = np.random.default_rng(2)
    data = tmp_path / "data"
    # Shapes with enough edges for the paper's 128 key points; each label gets both kinds.
    for i, frames in enumerate(make_sequence(a, rng, 40) for a in ACTIONS for _ in range(4)):
        write_video(data / ("a", "b")[i % 2] / f"seq{i:02d}.avi", frames, 30.0)
    flags = ["--stride", "1", "--json"]
    out = json.loads(flexstate("train", data, "-o", tmp_path / "m.flexmodel", *flags).stdout)
    assert out["method"] == "paper" and out["backoff"] == BACKOFF_REASON
    model = load_model(tmp_path / "m.flexmodel")
    assert model.meta["backoff"] == BACKOFF_REASON and model.config.decision.min_frames > 10**6
    info = flexstate("info", tmp_path / "m.flexmodel").stdout
    assert "back-off" in info and "final only" in info
    out = flexstate("classify", tmp_path / "m.flexmodel", data, "--json").stdout
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) == 8 and all(r["decision_frame"] is None and r["method"] == "paper" for r in rows)
    keep = json.loads(flexstate("train", data, "-o", tmp_path / "k.flexmodel", *flags, "--no-backoff").stdout)
    assert keep["method"] == "flex" and keep["backoff"] is None
