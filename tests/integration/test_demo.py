"""``flexstate demo``: daemon subprocess + replay + live decisions + summary, exit 0."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from daemon_helpers import interruptible

from flexstate_clients.zenoh_args import free_port
from synth import ellipse_sequence, write_video

N_FRAMES = 40
PLAN = [("heighten", 701), ("widen", 702), ("widen", 703)]


def _demo(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", "demo", *args],
                          capture_output=True, text=True, timeout=timeout)


def _nobody_listens(port: int) -> bool:
    # connect, not bind: the daemon's closed connections may linger in TIME_WAIT.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


def test_demo_runs_the_whole_loop_and_cleans_up(tiny_model_path: Path, tmp_path: Path) -> None:
    data = tmp_path / "data"
    for i, (action, seed) in enumerate(PLAN):
        (data / action).mkdir(parents=True, exist_ok=True)
        write_video(data / action / f"seq{i}.avi", ellipse_sequence(action, N_FRAMES, seed=seed))
    report_path = tmp_path / "report.json"
    # Someone already holds the endpoint asked for: the demo must move to a free port.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        proc = _demo("--model", str(tiny_model_path), "--data", str(data),
                     "--endpoint", f"tcp/127.0.0.1:{taken}", "--report", str(report_path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert f"tcp/127.0.0.1:{taken} is taken" in out
    used = int(re.search(r"daemon up on tcp/127\.0\.0\.1:(\d+)", out).group(1))
    assert used != taken
    # The replacement comes from outside the ephemeral range: no outgoing connection can take it
    # between the demo choosing it and the daemon binding it.
    low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    assert used < low or used > high

    # Live beliefs (bars per action) and decisions, then one summary row per sequence.
    assert re.search(r"^cam0 replay-\S+ seq\s+\d+ state .*heighten \S+ [01]\.\d\d \| widen ", out, re.M), out
    assert out.count("EARLY decision") == len(PLAN) and out.count("FINAL decision") == len(PLAN)
    assert out.index("FINAL decision") < out.index("every frame accounted for")
    for i, (action, _) in enumerate(PLAN):
        assert re.search(rf"^{action}/seq{i}\s+{action}\s", out, re.M), out
    assert "every frame accounted for: yes" in out
    report = json.loads(report_path.read_text())
    assert all(s["final_decision"] is not None for s in report["sequences"])
    right = sum(s["correct"] for s in report["sequences"])
    assert f"accuracy: {right}/{len(PLAN)} first decisions right" in out
    # The daemon was stopped: nobody listens on its port any more.
    assert _nobody_listens(used)


def test_keep_running_serves_until_ctrl_c(tiny_model_path: Path, tmp_path: Path) -> None:
    data = tmp_path / "data" / "widen"
    data.mkdir(parents=True)
    write_video(data / "s.avi", ellipse_sequence("widen", N_FRAMES, seed=9))
    port = free_port()
    demo = subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", "demo", "--model",
                             str(tiny_model_path), "--data", str(data.parent), "--endpoint",
                             f"tcp/127.0.0.1:{port}", "--keep-running", "--belief-rate", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # Ctrl-C-able whatever this run inherited; a group of its own, so a
                            # demo that must be killed takes its daemon with it.
                            preexec_fn=interruptible, process_group=0)
    try:
        lines = []
        for line in demo.stdout:  # until the demo says the daemon keeps serving
            lines.append(line)
            if "keeps serving" in line:
                break
        assert "keeps serving" in lines[-1], "".join(lines) + demo.stderr.read()
        status = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "query", "status",
                                 "-e", f"tcp/127.0.0.1:{port}", "--compact"],
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0 and json.loads(status.stdout)["counters"]["received"] == N_FRAMES
        demo.send_signal(signal.SIGINT)  # Ctrl-C: the demo stops its daemon and exits 0
        assert demo.wait(30) == 0
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait(10)
    assert _nobody_listens(port)


def test_demo_says_why_when_the_daemon_cannot_start(tmp_path: Path) -> None:
    bad = tmp_path / "broken.flexmodel"
    bad.write_bytes(b"not a model at all")
    data = tmp_path / "data" / "widen"
    data.mkdir(parents=True)
    write_video(data / "s.avi", ellipse_sequence("widen", 10, seed=1))
    proc = _demo("--model", str(bad), "--data", str(data.parent),
                 "--endpoint", f"tcp/127.0.0.1:{free_port()}", timeout=60)
    assert proc.returncode == 2
    assert "the daemon exited with code" in proc.stderr and "broken.flexmodel" in proc.stderr
    assert "Traceback (most recent call last)" not in proc.stderr.split("daemon exited")[0]


def test_demo_missing_model_file_is_one_clear_line(tmp_path: Path) -> None:
    proc = _demo("--model", str(tmp_path / "nope.flexmodel"), "--data", str(tmp_path))
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"flexstate demo: error: --model {tmp_path / 'nope.flexmodel'}: no such file"


def test_demo_simulates_and_says_when_the_model_does_not_fit(tiny_model_path: Path) -> None:
    # The simulator writes 256x256 frames, the tiny model takes 64x64: the daemon rejects
    # every frame (counted), and the demo says why instead of showing empty decisions.
    proc = _demo("--model", str(tiny_model_path), "-n", "2", "--frames", "40", "--seed", "2",
                 "--endpoint", f"tcp/127.0.0.1:{free_port()}", timeout=180)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "simulating 2 sequences (seed 2)" in proc.stdout
    labels = re.findall(r"^(success|failure)/\S+\s+(success|failure)\s", proc.stdout, re.M)
    assert len(labels) == 2 and all(folder == label for folder, label in labels)
    assert "rejected 80)" in proc.stdout
    # The reason is the daemon's word for a frame of another size ("size" since it checks the
    # payload's length before anything is copied, "shape" before).
    assert re.search(r"flexstate demo: error: the daemon scored none of the frames \(rejected: (size|shape) 80\); "
                     + re.escape(f"{tiny_model_path.name} takes 64x64 frames"), proc.stderr), proc.stderr


@pytest.mark.slow
def test_demo_default_simulates_and_uses_the_shipped_model(tmp_path: Path) -> None:
    proc = _demo("-n", "2", "--seed", "5", "--endpoint", f"tcp/127.0.0.1:{free_port()}",
                 "--report", str(tmp_path / "r.json"), timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "simulating 2 sequences (seed 5)" in proc.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert len(report["sequences"]) == 2 and report["accounted"] is True
    assert all(s["final_decision"] is not None and s["label"] for s in report["sequences"])


def test_demo_runs_from_a_folder_that_holds_one_named_flexstate(tiny_model_path: Path, tmp_path: Path) -> None:
    # A checkout or a dataset folder called `flexstate` in the working directory shadowed the
    # package in the helpers run with `python -m` (the simulator: ImportError ... '__version__').
    (tmp_path / "flexstate").mkdir()
    script = Path(sys.executable).with_name("flexstate")     # the console script a user runs
    proc = subprocess.run([str(script), "demo", "--model", str(tiny_model_path), "-n", "1", "--frames", "20",
                           "--seed", "3", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--belief-rate", "0"],
                          capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert "ImportError" not in proc.stdout + proc.stderr and "Traceback" not in proc.stderr
    # Simulated and served: the tiny model takes 64x64 frames, so the daemon says it scored none.
    assert proc.returncode == 2 and "the daemon scored none of the frames (rejected: " in proc.stderr
