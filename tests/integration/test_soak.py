"""The soak with faults, short: bench/soak.py as it runs for ten minutes, here for about 30 s
of traffic (every fault once: subscribers coming and going, a slow subscriber, the camera
sender SIGKILLed mid-episode, the router SIGKILLed and restarted, the daemon SIGKILLed and
restarted), all real processes through the secured router, with the tiny model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import ellipse_sequence

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_short_soak_with_every_fault_passes_its_checks(tiny_model_path: Path, tmp_path: Path) -> None:
    frames = tmp_path / "frames.npy"
    np.save(frames, np.stack([ellipse_sequence("widen", 60, seed=1), ellipse_sequence("heighten", 60, seed=2)]))
    out = tmp_path / "soak.json"
    run = subprocess.run(
        [sys.executable, str(REPO / "bench" / "soak.py"), "--minutes", "0.35", "--interval", "3.5", "--router-down", "1",
         "--rate", "500", "--model", str(tiny_model_path), "--frames-npy", str(frames), "--settle", "0.8",
         # A daemon lives ~25 s here: too short to judge its resident set (the 10-minute run does).
         "--rss-slack", "1e9", "--out", str(out), "--keep", str(tmp_path / "logs"), "--check"],
        capture_output=True, text=True, timeout=240)
    assert out.exists(), run.stdout + run.stderr
    result = json.loads(out.read_text())
    logs = "\n".join(p.read_text(errors="replace")[-1500:] for p in (tmp_path / "logs").glob("*.log"))
    assert run.returncode == 0, json.dumps(result["checks"]) + run.stdout[-3000:] + logs
    faults = [f["fault"] for f in result["faults"]]
    assert faults == ["steady", "subscribers", "slow_subscriber", "camera_kill", "router_kill", "daemon_kill"]
    rows = {r["fault"]: r for r in result["intervals"]}
    # Where the fault leaves the frame path alone, the frames sent were processed or decimated
    # (frames go with congestion control DROP, so a loaded machine may lose a few on the way).
    for fault in ("steady", "subscribers", "slow_subscriber"):
        r = rows[fault]
        assert r["sent"] > 0 and r["rejected"] == 0 and r["lost_in_transit"] <= r["sent"] // 100, r
        assert r["processed"] + r["decimated"] + r["dropped"] + r["lost_in_transit"] == r["sent"], r
    # The kills were mid-episode, and the daemon came back each time.
    assert next(f for f in result["faults"] if f["fault"] == "camera_kill")["mid_episode"]
    assert next(f for f in result["faults"] if f["fault"] == "router_kill")["same_daemon"]
    eps = result["episodes"]
    assert eps["without_final_unexplained"] == []
    assert eps["final_decisions"] > 0 and eps["final_reasons"].get("superseded", 0) >= 1   # the camera's cut one
