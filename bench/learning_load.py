"""Does on-line learning cost the frame path anything?

    python bench/learning_load.py --model M --data DATA [--loop 2] [--out bench/results/<today>/daemon-learning.json]

Two runs of the real daemon fed by ``flexstate replay DATA --rate 1000 --feedback`` over
loopback Zenoh, every frame processed (the model's stride must be 1), ``--busy-poll``: one
serving a fixed model (the outcomes go nowhere), one with ``--learn --learn-to FILE
--refit-every 10`` (every outcome learnt and written, refits running in the background during
the replay). Reported per run: frames sent / processed / dropped, capture->belief p50 / p99 /
max (the replay's report), daemon CPU (its own and its children's, the refit processes),
and the learner's counters at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from procstat import children_cpu_s, cpu_s


def _cpu_s(pid: int) -> tuple[float, float]:
    """(own, children's waited-for) CPU seconds of a process."""
    return cpu_s(pid), children_cpu_s(pid)


def run(model: Path, data: Path, loop: int, learn: bool, tmp: Path) -> dict[str, Any]:
    import zenoh

    from flexstate_clients import wire
    from flexstate_clients._daemon_proc import DaemonProcess
    from flexstate_clients.zenoh_args import free_port, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    prefix = f"ll{uuid.uuid4().hex[:6]}"
    extra = ["--learn-to", str(tmp / "learnt.flexmodel"), "--refit-every", "10"] if learn else []
    daemon = DaemonProcess(["--model", str(model), "--listen", endpoint, "--prefix", prefix, "--busy-poll", *extra],
                           tmp / f"daemon-{'learn' if learn else 'fixed'}.log")
    try:
        daemon.wait_ready_with(["-e", endpoint], wire.Keys(prefix, "cam0"), 60.0)
        report = tmp / f"report-{'learn' if learn else 'fixed'}.json"
        cpu0 = _cpu_s(daemon.pid)
        t0 = time.perf_counter()
        rp = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "replay", str(data), "-e", endpoint,
                             "--prefix", prefix, "--rate", "1000", "--loop", str(loop), "--feedback", "--quiet",
                             "--report", str(report), "--connect-timeout", "30", "--settle", "10"],
                            capture_output=True, text=True)
        wall = time.perf_counter() - t0
        cpu1 = _cpu_s(daemon.pid)
        if rp.returncode != 0:
            raise RuntimeError(rp.stdout + rp.stderr)
        r = json.loads(report.read_text())
        with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
            st = next(wire.check_status(x.ok.payload.to_bytes()) for x in s.get(wire.Keys(prefix, "cam0").status,
                                                                                 timeout=5) if x.ok is not None)
    finally:
        daemon.stop(timeout=30)
    lr = st.get("learning") or {}
    return {"learn": learn, "sent": r["sent"], "processed": r["processed"], "decimated": r["decimated"],
            "dropped": r["dropped"], "rejected": r["rejected"], "accounted": r["accounted"],
            "beliefs_received": r["beliefs_received"], "latency_ms": r["latency_ms"],
            "daemon_latency_ms": r["daemon_latency_ms"], "send_s": r["rate"]["send_s"],
            "achieved_hz": r["rate"]["achieved_hz"], "wall_s": round(wall, 1),
            "daemon_cpu_cores": round((cpu1[0] - cpu0[0]) / wall, 3),
            "final_accuracy": r.get("final_accuracy"),
            "learning": {k: lr.get(k) for k in ("learnt", "rejected", "rejected_reasons", "refits", "refits_skipped",
                                                "refit_failures", "last_refit_s", "written", "write_errors",
                                                "training_episodes", "online_episodes")} if learn else None,
            "feedback": r.get("learning")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--loop", type=int, default=2)
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / time.strftime("%Y-%m-%d", time.gmtime())
                    / "daemon-learning.json")
    a = ap.parse_args()
    out: dict[str, Any] = {"when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "model": str(a.model),
                           "data": str(a.data), "loop": a.loop, "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="flexstate-learning-load-") as tmp:
        for learn in (False, True):
            r = run(a.model, a.data, a.loop, learn, Path(tmp))
            out["learning" if learn else "fixed"] = r
            lat = r["latency_ms"]
            print(f"{'learning' if learn else 'fixed   '}: sent {r['sent']} processed {r['processed']} dropped "
                  f"{r['dropped']} p50 {lat['p50']} p99 {lat['p99']} max {lat['max']} ms, daemon "
                  f"{r['daemon_cpu_cores']} cores; {r['learning']}", flush=True)
    out["load_after"] = os.getloadavg()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
