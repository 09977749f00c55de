"""flexstate.evaluation.early: both methods on the same splits, on tiny synthetic data (seconds)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from flexstate.config import FlexConfig, ModelConfig
from flexstate.evaluation.early import (
    THRESHOLDS,
    EpisodeRecord,
    _run_flex,
    compare,
    flex_numbers,
    tradeoff,
)
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.paper.classify import extract_features
from flexstate.methods.stopping import first_decision
from synth import make_sequence, write_dataset

# The tiny paper configuration of test_cli.py (stride 1 here: the frames are already strided).
PAPER = ModelConfig(stride=1, n_shapemes=12, n_states=4, n_components=3).replace(
    features__n_keypoints=48, features__min_edge_points=48)
# evidence_penalty 1: the default (6 x 0.5 log N nats) is more than N log 2, all a time can gain, for
# N <= 10 training sequences (see docs/results.md), and these tests train on 6.
FLEX = FlexConfig(stride=1, n_folds=3, min_frames=4, evidence_penalty=1.0)


def _moving(up: bool, rng: np.random.Generator, n: int = 30) -> np.ndarray:
    """A bright square drifting up or down on a dark field (what the flex numbers see) that
    also turns from a square into a triangle-ish blob (what the shape contexts see)."""
    f = make_sequence("square_to_tri" if up else "tri_to_square", rng, n_frames=n, size=64)
    y0 = int(rng.integers(26, 32))
    for t in range(n):
        y = y0 + (-t // 3 if up else t // 3)
        f[t, max(0, y):y + 6, 4:10] = 230
    return f


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    labels = ["up", "down"] * 5
    seqs = [_moving(lab == "up", rng) for lab in labels]
    fn = [np.arange(len(s)) for s in seqs]
    return seqs, labels, fn


@pytest.fixture(scope="module")
def comparison(data):
    seqs, labels, fn = data
    nums = flex_numbers(seqs, FLEX)
    feats = extract_features(seqs, PAPER, frame_numbers=fn)
    return compare(labels, flex_config=FLEX, paper_config=PAPER, numbers=nums, features=feats,
                   frame_numbers=fn, repeats=2, train_per_class=3, deadline_frame=20)


def test_runs_on_the_same_splits_and_numbers_are_in_range(comparison):
    c = comparison
    assert set(c.methods) == {"flex", "paper"} and c.repeats == 2
    flex, paper = c.records["flex"], c.records["paper"]
    # the same test sequences, split by split, for both methods
    assert [(r.split, r.index) for r in flex] == [(r.split, r.index) for r in paper]
    assert len(flex) == 2 * 4
    for m in c.methods.values():
        for v in (m.final_balanced_accuracy, m.decided, m.right_by_deadline, m.earliness,
                  m.decision_accuracy, m.harmonic_mean, m.novel_rate):
            assert 0.0 <= v <= 1.0
        lo, hi = m.early_precision_ci
        assert 0.0 <= lo <= hi <= 1.0
        if m.early_precision is not None:
            assert lo <= m.early_precision <= hi
        assert m.right_by_deadline <= m.decision_accuracy + 1e-12
        assert len(m.rate_over_time) == 30 and all(0 <= r <= 1 for r in m.rate_over_time)
    # a square drifting up or down: the silhouette numbers see it
    assert c.methods["flex"].final_balanced_accuracy >= 0.75
    json.dumps(c.to_dict())      # the report is JSON as it stands


def test_tradeoff_is_monotone_in_the_threshold(comparison):
    for m in comparison.methods.values():
        tr = m.tradeoff
        assert tr["threshold"] == sorted(tr["threshold"]) and len(tr["threshold"]) == len(THRESHOLDS)
        # a higher threshold never decides more, nor earlier
        assert all(a >= b for a, b in zip(tr["decided"][:-1], tr["decided"][1:], strict=True))
        assert all(a <= b + 1e-9 for a, b in zip(tr["earliness"][:-1], tr["earliness"][1:], strict=True))
        for acc, e, hm in zip(tr["accuracy"], tr["earliness"], tr["hm"], strict=True):
            assert 0 <= acc <= 1 and 0 < e <= 1 and 0 <= hm <= 1


def test_tradeoff_of_all_records_at_once_equals_one_record_at_a_time():
    """Records of different lengths, some blocked (novel): the padded batch gives what each
    trace's own first decision gives."""
    rng = np.random.default_rng(4)
    records = []
    for i in range(40):
        T = int(rng.integers(8, 30))
        p0 = np.clip(0.5 + np.cumsum(rng.normal(0, 0.1, T)), 0, 1)
        blocked = np.zeros(T, bool)
        if i % 6 == 0:
            blocked[T // 2:] = True
        records.append(EpisodeRecord(split=0, index=i, truth=i % 2, final=int(rng.integers(0, 2)), early_t=None,
                                     early_frame=None, early_action=None, early_probability=None, n_frames=T,
                                     n_source=T, trace=np.stack([p0, 1 - p0], 1), blocked=blocked,
                                     frame_numbers=np.arange(T)))
    thresholds = [0.55, 0.7, 0.9]
    got = tradeoff(records, 3, 4, thresholds)
    for j, thr in enumerate(thresholds):
        ds = [first_decision(r.trace, thr, 3, 4, r.blocked) for r in records]
        right = sum((r.final if d is None else d[1]) == r.truth for r, d in zip(records, ds, strict=True))
        when = [1.0 if d is None else (d[0] + 1) / r.n_frames for r, d in zip(records, ds, strict=True)]
        assert got["decided"][j] == pytest.approx(sum(d is not None for d in ds) / 40)
        assert got["accuracy"][j] == pytest.approx(right / 40)
        assert got["earliness"][j] == pytest.approx(np.mean(when), abs=1e-6)
    assert 0 < got["decided"][0] < 1       # some fire, some do not


def test_first_decision_rule():
    trace = np.array([[0.5, 0.5]] * 3 + [[0.95, 0.05]] * 4 + [[0.2, 0.8]] * 3)
    assert first_decision(trace, 0.9, 3, 1) == (5, 0)
    assert first_decision(trace, 0.9, 3, 8) is None          # the streak broke before frame 8
    assert first_decision(trace, 0.75, 3, 8) == (9, 1)
    blocked = np.zeros(10, bool)
    blocked[4:] = True
    assert first_decision(trace, 0.9, 3, 1, blocked) is None


def test_flex_reader_matches_classify_frames(data):
    seqs, labels, _ = data
    m = FlexMethodModel.fit(seqs[:6], labels[:6], FLEX)
    nums = flex_numbers(seqs[6:], FLEX)
    for s, n in zip(seqs[6:], nums[m.polarity], strict=True):
        r = m.classify_frames(s)
        trace, _, dec, fin = _run_flex(m, n, np.arange(len(s)))
        np.testing.assert_allclose(trace, r.trace)
        assert dec == r.decision and fin == r.final


def test_cli_evaluate_method_flex_writes_report(tmp_path):
    data = write_dataset(tmp_path / "data", n_per_action=3, n_frames=24, size=64)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "evaluate", str(data),
                           "--method", "flex", "--repeats", "2", "--train-per-class", "2",
                           "--stride", "2", "-M", "48", "-K", "12", "-R", "4", "-Q", "3",
                           "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "decided right by frame 264" in proc.stdout
    res = json.loads((out / "results.json").read_text())
    assert res["repeats"] == 2 and set(res["methods"]) == {"flex", "paper"}
    assert len(res["episodes"]["flex"]) == len(res["episodes"]["paper"]) == 2 * 2
    assert "| final balanced accuracy" in (out / "results.md").read_text()
    for png in ("tradeoff.png", "rate_over_time.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    bad = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "evaluate", str(data),
                          "--deadline", "soon", "--out", str(out)], capture_output=True, text=True)
    assert bad.returncode == 2 and "--deadline" in bad.stderr and "Traceback" not in bad.stderr


def test_event_numbers_read_the_splits_where_they_win_out_of_fold(data, comparison):
    """compare(events=...): a split whose event reader reaches CHOOSE_AT out of fold is read
    by it (final decisions only, its answer the reader's), as train serves it; a split where
    it does not is read exactly as without event numbers."""
    seqs, labels, fn = data
    nums = flex_numbers(seqs, FLEX)
    feats = extract_features(seqs, PAPER, frame_numbers=fn)
    y = np.array([lab == "up" for lab in labels], int)     # actions sorted: down 0, up 1
    rng = np.random.default_rng(3)
    telling = y[:, None] * np.array([3.0, 1.0, 2.0, 0.5]) + rng.normal(0, 0.01, (len(y), 4))
    c = compare(labels, flex_config=FLEX, paper_config=PAPER, numbers=nums, features=feats,
                frame_numbers=fn, repeats=1, train_per_class=3, events=telling)
    assert all(e["events"] for e in c.methods["flex"].estimates)
    for r in c.records["flex"]:
        assert r.early_t is None and r.final == r.truth and np.all(r.trace == 0.5)
    assert "fold-event reader" in c.methods["flex"].rule and c.meta["events"] is True
    # numbers that say nothing: the splits not chosen are the comparison without them
    noise = rng.normal(0, 1, (len(y), 4))
    c2 = compare(labels, flex_config=FLEX, paper_config=PAPER, numbers=nums, features=feats,
                 frame_numbers=fn, repeats=1, train_per_class=3, events=noise)
    kept = [rep for rep, e in enumerate(c2.methods["flex"].estimates) if not e["events"]]
    assert kept, "with noise for event numbers some split keeps the silhouette read-out"
    for rep in kept:
        a = [r for r in c2.records["flex"] if r.split == rep]
        b = [r for r in comparison.records["flex"] if r.split == rep]
        assert [(r.index, r.final, r.early_t) for r in a] == [(r.index, r.final, r.early_t) for r in b]
        assert all(np.array_equal(u.trace, v.trace) for u, v in zip(a, b, strict=True))
