"""The replay client against the real daemon: both as subprocesses, real video files, a real
Zenoh link on a free loopback port. The client's report must agree with the daemon's own
counters and with the model run offline over the same frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexstate.io.data import read_frames
from flexstate.io.persist import load_model
from synth import ELLIPSE_ACTIONS as ACTIONS
from synth import ellipse_sequence, write_video

N_FRAMES = 40
PLAN = [("heighten", 601), ("widen", 602), ("heighten", 603), ("widen", 604)]


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def _target(daemon) -> list[str]:
    return ["-e", daemon.endpoint, "--prefix", daemon.prefix, "--cam", daemon.cam]


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    for i, (action, seed) in enumerate(PLAN):
        (root / action).mkdir(parents=True, exist_ok=True)
        write_video(root / action / f"seq{i}.avi", ellipse_sequence(action, N_FRAMES, seed=seed))
    return root


def test_replay_report_matches_the_daemon_and_the_model(daemon, dataset: Path, tmp_path: Path) -> None:
    report_path = tmp_path / "report.json"
    # Generous waits: the machine may be busy; nothing here measures speed.
    proc = _cli("replay", str(dataset), *_target(daemon), "--report", str(report_path), "--check",
                "--connect-timeout", "20", "--settle", "10")
    assert proc.returncode == 0, proc.stdout + proc.stderr + daemon.log()[-3000:]
    report = json.loads(report_path.read_text())
    summary = {k: report[k] for k in ("sent", "received", "processed", "decimated", "dropped",
                                      "rejected", "beliefs_received", "counters_delta")}
    model = load_model(daemon.model_path)
    stride = model.config.stride
    n_proc = len(range(0, N_FRAMES, stride))

    # Every frame accounted for, one belief per processed frame.
    assert report["sent"] == len(PLAN) * N_FRAMES == report["received"], summary
    assert report["processed"] == report["beliefs_received"] == len(PLAN) * n_proc, summary
    assert report["decimated"] == report["sent"] - report["processed"], summary
    assert report["dropped"] == 0 and report["rejected"] == 0, summary
    assert report["sent"] == (report["processed"] + report["decimated"] + report["dropped"]
                              + report["rejected"])
    assert report["accounted"] is True and report["lost_in_transit"] == 0
    for key in ("p50", "p99", "max"):
        assert report["latency_ms"][key] > 0
    assert report["latency_ms"]["n"] == report["beliefs_received"]
    assert sum(report["latency_histogram"]["counts"]) == report["beliefs_received"]
    assert report["rate"]["achieved_hz"] > 0

    # Each sequence: its own episode, a belief per processed frame, and the decisions the
    # model makes offline on the same (losslessly stored) frames.
    seqs = report["sequences"]
    assert sorted(Path(s["path"]).name for s in seqs) == [f"seq{i}.avi" for i in range(len(PLAN))]
    assert len({s["episode"] for s in seqs}) == len(PLAN)
    for s in seqs:
        action = PLAN[int(Path(s["path"]).stem[3:])][0]
        frames = read_frames(s["path"])
        want = model.classify_frames(frames[::stride], rng=np.random.default_rng(model.config.seed))
        assert s["label"] == action and s["frames"] == N_FRAMES and s["beliefs"] == n_proc, s
        assert s["final_decision"] == want.action, s
        assert want.decision is not None
        assert (s["decision"], s["decision_kind"], s["decision_frame"]) == (
            want.decision.action, "early", want.decision.frame), s
        assert s["correct"] is (want.decision.action == action)
    assert report["daemon"]["model_id"] == model.model_id

    # The table on stdout says the same.
    assert f"frames sent        {report['sent']}" in proc.stdout
    assert "accounted        yes" in proc.stdout


def test_query_and_a_late_sub_answer_after_a_replay(daemon, dataset: Path, tmp_path: Path) -> None:
    report_path = tmp_path / "report.json"
    seq = dataset / "widen" / "seq1.avi"
    proc = _cli("replay", str(seq), "--label", "widen", *_target(daemon), "--report", str(report_path),
                "--quiet", "--connect-timeout", "20", "--settle", "10")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(report_path.read_text())

    status = _cli("query", "status", *_target(daemon))
    assert status.returncode == 0, status.stderr
    st = json.loads(status.stdout)
    assert st["counters"]["received"] == report["sent"] == N_FRAMES
    assert st["counters"]["processed"] == report["processed"]
    assert st["episode"] is None  # the replay ended its episode

    belief = _cli("query", "belief", "--compact", *_target(daemon))
    assert belief.returncode == 0, belief.stderr
    b = json.loads(belief.stdout)
    assert b["episode"] == report["sequences"][0]["episode"]
    assert b["frame"] == N_FRAMES - 1 - (N_FRAMES - 1) % load_model(daemon.model_path).config.stride
    assert b["actions"] == list(ACTIONS)

    # A live view started after the replay still gets that episode's decisions (the
    # daemon's decision cache), early first.
    late = _cli("sub", "--decisions-only", "--json", "--count", "2", "--duration", "15",
                *_target(daemon))
    assert late.returncode == 0, late.stderr
    got = [json.loads(x) for x in late.stdout.splitlines()]
    ep = report["sequences"][0]["episode"]
    assert [(d["topic"], d["episode"], d["kind"]) for d in got] == [
        ("decision", ep, "early"), ("decision", ep, "final")]
    assert got[1]["action"] == report["sequences"][0]["final_decision"]


def test_query_belief_before_any_frame_says_why(daemon) -> None:
    proc = _cli("query", "belief", *_target(daemon), "--timeout", "1")
    assert proc.returncode == 3
    assert "is up" in proc.stderr and "no belief to give yet (0 frames processed)" in proc.stderr
