"""``flexstate replay --cams``: every sequence to several cameras at once, against real daemons
(two single-camera ``flexstate serve`` processes in one Zenoh peer mesh, one per camera, with
different strides so their numbers differ). Each report row and each camera's totals must
agree with that camera's daemon's own counters, and the totals with their sum."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from flexstate.io.persist import load_model
from synth import ellipse_sequence, write_video

N_FRAMES = 30
PLAN = [("heighten", 701), ("widen", 702), ("widen", 703)]
TOTALS = ("sent", "received", "processed", "decimated", "dropped", "rejected", "beliefs_received",
          "lost_in_transit")


def _cli(*args: str, timeout: float = 90) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_every_sequence_goes_to_every_camera_and_the_totals_add_up(daemon_factory, tmp_path: Path) -> None:
    root = tmp_path / "data"
    for i, (action, seed) in enumerate(PLAN):
        write_video(root / action / f"seq{i}.avi", ellipse_sequence(action, N_FRAMES, seed=seed))
    cam0 = daemon_factory(cam="cam0")
    # The second camera's daemon joins the first one's endpoint (one mesh, as behind a router)
    # and processes every frame; the first keeps the model's stride.
    cam1 = daemon_factory("--connect", cam0.endpoint, "--stride", "1", cam="cam1", prefix=cam0.prefix)
    report_path = tmp_path / "report.json"
    proc = _cli("replay", str(root), "-e", cam0.endpoint, "--prefix", cam0.prefix, "--cams", "cam0,cam1",
                "--report", str(report_path), "--check", "--quiet", "--connect-timeout", "20",
                "--settle", "10")
    assert proc.returncode == 0, proc.stdout + proc.stderr + cam0.log()[-2000:] + cam1.log()[-2000:]
    report = json.loads(report_path.read_text())
    stride = {"cam0": load_model(cam0.model_path).config.stride, "cam1": 1}
    assert stride["cam0"] > 1   # else the two cameras would not differ

    # One row per sequence and camera, sequence by sequence; the same episode id on both.
    rows = report["sequences"]
    assert [(Path(r["path"]).name, r["cam"]) for r in rows] == [
        (f"seq{i}.avi", cam) for i in range(len(PLAN)) for cam in ("cam0", "cam1")]
    for a, b in zip(rows[::2], rows[1::2], strict=True):
        assert a["episode"] == b["episode"] and a["first_seq"] == b["first_seq"]

    with cam0.session() as s:
        statuses = {"cam0": cam0.status(s), "cam1": cam1.status(s)}
    for cam, st in statuses.items():
        counters, mine = st["counters"], report["cams"][cam]
        n_proc = len(range(0, N_FRAMES, stride[cam]))
        # The camera's totals are its daemon's counters (fresh daemons: the deltas are the counters).
        assert mine["sent"] == len(PLAN) * N_FRAMES == counters["received"] == mine["received"], mine
        assert mine["processed"] == counters["processed"] == len(PLAN) * n_proc, mine
        assert mine["decimated"] == counters["decimated"], mine
        assert mine["dropped"] == counters["dropped"] == 0, mine
        assert mine["rejected"] == counters["bad"] + counters["outside_episode"] == 0, mine
        assert mine["beliefs_received"] == counters["published"] == mine["processed"], mine
        assert mine["accounted"] is True and mine["lost_in_transit"] == 0
        assert mine["latency_ms"]["n"] == mine["beliefs_received"]
        assert mine["daemon"]["cam"] == cam and mine["daemon"]["model_id"] == st["model_id"]
        assert counters["episodes"] == len(PLAN)
        cam_rows = [r for r in rows if r["cam"] == cam]
        assert all(r["beliefs"] == n_proc and r["frames"] == N_FRAMES for r in cam_rows), cam_rows
        assert all(r["final_decision"] is not None for r in cam_rows), cam_rows
        assert mine["decisions_received"] == counters["decisions"]
        assert sum(r["beliefs"] for r in cam_rows) == mine["beliefs_received"]

    # The totals are the sums over the cameras, and add up themselves.
    for key in TOTALS:
        assert report[key] == sum(report["cams"][c][key] for c in ("cam0", "cam1")), key
    assert report["sent"] == report["processed"] + report["decimated"] + report["dropped"] + report["rejected"]
    assert report["accounted"] is True
    assert report["latency_ms"]["n"] == report["beliefs_received"]
    assert sum(report["latency_histogram"]["counts"]) == report["beliefs_received"]
    assert report["rate"]["target_hz"] == 1000.0

    # The table: the sums, then a line per camera, and a cam column.
    assert f"frames sent        {2 * len(PLAN) * N_FRAMES}" in proc.stdout
    assert proc.stdout.count("accounted yes") == 2
    assert len([line for line in proc.stdout.splitlines() if " cam1 " in line]) == len(PLAN) + 1


def test_cams_and_cam_together_or_a_camera_twice_is_a_usage_error(tmp_path: Path) -> None:
    video = write_video(tmp_path / "w.avi", ellipse_sequence("widen", 5, seed=1))
    for flags, says in ((["--cam", "left", "--cams", "a,b"], "--cam and --cams"),
                        (["--cams", "a,a"], "each once"), (["--cams", "a,,b"], "each once"),
                        (["--cams", "a,b/c"], "--cams")):
        proc = _cli("replay", str(video), *flags, "--connect-timeout", "1")
        assert proc.returncode == 2 and says in proc.stderr, (flags, proc.stderr)
