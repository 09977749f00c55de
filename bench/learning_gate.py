"""What the gated on-line learning costs (docs/learning.md, *Costs*).

    python bench/learning_gate.py [--sizes 8,16,24,32] [--flood 50000] [--out bench/results/<today>/learning-gate.json]

1. ``refit``: flexstate's method on synthetic ellipse episodes of 128 steps of the model's
   clock (256 frames at stride 2, the length of a dynamic-preset episode's record), N kept
   episodes: the seconds of a refit, of its gate (two cross-validated fittings on 3 folds),
   and the model file's bytes; the file's growth per kept episode is the slope.
2. ``flood`` (``--flood N``): the real daemon serving the tiny flex model with ``--learn``,
   frames streamed at ~250 Hz (every frame processed), while N outcomes for unknown episode
   ids arrive as fast as one publisher sends them: once during a refit (held by the test
   hook ``FLEXSTATE_TEST_HOLD_REFIT``, once its child has computed) and once outside one,
   from a session of its own. Reported: the daemon's RSS before and after,
   capture->publish p50 / p99 / max of the beliefs of the episode streamed during the flood
   against one streamed before it (and one during the held refit without the flood), and
   where every outcome went.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "service")]


def _sequences(n: int, n_frames: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    from synth import ellipse_sequence

    seqs, labels = [], []
    for i in range(n):
        action = ("widen", "heighten")[i % 2]
        seqs.append(ellipse_sequence(action, n_frames, seed=seed + i))
        labels.append(action)
    return seqs, labels


def refit_costs(sizes: list[int]) -> list[dict[str, Any]]:
    from synthetic import TINY_FLEX

    from flexstate.io.persist import model_bytes
    from flexstate.learning import gate
    from flexstate.methods.flex.flexmethod import FlexMethodModel

    out = []
    seqs, labels = _sequences(max(sizes), 256, 20_000)
    for n in sizes:
        t0 = time.perf_counter()
        model = FlexMethodModel.fit([s[::TINY_FLEX.stride] for s in seqs[:n]], labels[:n], TINY_FLEX)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        new = model.refit()
        refit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        verdict = gate(model, new)
        gate_s = time.perf_counter() - t0
        size = len(model_bytes(model))
        row = {"kept_episodes": n, "steps_per_episode": int(len(model.training.episodes[0].arrays["numbers"])),
               "fit_s": round(fit_s, 3), "refit_s": round(refit_s, 3), "gate_s": round(gate_s, 3),
               "file_bytes": size, "gate_passed": verdict.passed}
        print(row, flush=True)
        out.append(row)
    if len(out) >= 2:
        ns = np.array([r["kept_episodes"] for r in out], float)
        for key in ("file_bytes", "refit_s", "gate_s"):
            slope = np.polyfit(ns, np.array([r[key] for r in out], float), 1)[0]
            out[-1][f"{key}_per_episode"] = round(float(slope), 4 if key != "file_bytes" else 0)
    return out


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _latency(beliefs: list[dict[str, Any]]) -> dict[str, float]:
    ms = np.array([(b["t_publish_ns"] - b["t_capture_ns"]) / 1e6 for b in beliefs])
    if not len(ms):
        return {"n": 0}
    return {"n": int(len(ms)), "p50_ms": round(float(np.percentile(ms, 50)), 2),
            "p99_ms": round(float(np.percentile(ms, 99)), 2), "max_ms": round(float(ms.max()), 2)}


def flood(n: int, tmp: Path) -> dict[str, Any]:
    import zenoh
    from daemon_helpers import Collector, client_conf, send_sequence
    from synthetic import train_tiny_flex_model

    from flexstate_clients import wire
    from flexstate_clients._daemon_proc import DaemonProcess
    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import free_port
    from synth import ellipse_sequence

    model = tmp / "tiny-flex.flexmodel"
    train_tiny_flex_model(model)
    hold = tmp / "hold"
    hold.touch()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"lg{uuid.uuid4().hex[:6]}", "cam0")
    daemon = DaemonProcess(["--model", str(model), "--listen", endpoint, "--prefix", keys.prefix, "--learn",
                            "--refit-every", "2", "--stride", "2"], tmp / "daemon.log",
                           env={**os.environ, "FLEXSTATE_TEST_HOLD_REFIT": str(hold)})
    block = dict(congestion_control=zenoh.CongestionControl.BLOCK)
    result: dict[str, Any] = {"outcomes": n}
    try:
        with zenoh.open(client_conf(endpoint)) as s:
            daemon.wait_ready(s, keys, 60.0, endpoint)
            col = Collector()
            col.subscribe(s, keys)

            def status() -> dict[str, Any]:
                for r in s.get(keys.status, timeout=5):
                    if r.ok is not None:
                        return wire.check_status(r.ok.payload.to_bytes())
                raise RuntimeError("no status")

            def wait(pred, timeout=120.0) -> dict[str, Any]:
                t_end = time.monotonic() + timeout
                st = status()
                while not pred(st) and time.monotonic() < t_end:
                    time.sleep(0.05)
                    st = status()
                return st

            seq = [0]

            def episode(name: str, n_frames: int = 1000) -> None:
                frames = ellipse_sequence(("widen", "heighten")[seq[0] % 2], n_frames, seed=31_000 + seq[0])
                send_sequence(s, keys, frames, name, seq0=seq[0] * 10_000, period_s=0.004)
                seq[0] += 1
                t_end = time.monotonic() + 30
                while col.final(name) is None and time.monotonic() < t_end:
                    time.sleep(0.02)

            def flooding() -> float:
                # A session of its own, as a controller's would be: the frames do not queue
                # behind the flood in the sender.
                with zenoh.open(client_conf(endpoint)) as fs:
                    pub = fs.declare_publisher(keys.outcome, **block)
                    t0 = time.perf_counter()
                    for i in range(n):
                        pub.put(wire.pack({"v": 1, "episode": f"nobody-{uuid.uuid4().hex[:8]}-{i}",
                                           "label": "widen"}))
                    took = time.perf_counter() - t0
                    pub.undeclare()
                return took

            def phase(name: str) -> dict[str, Any]:
                before = status()["learning"]["rejected_reasons"]
                rss0 = _rss_mb(daemon.pid)
                sent: dict[str, float] = {}
                th = threading.Thread(target=lambda: sent.update(s=flooding()))
                th.start()
                episode(f"{name}-during")
                th.join()
                st = wait(lambda st: sum(st["learning"]["rejected_reasons"].values()) - sum(before.values()) >= n,
                          timeout=60)
                after = st["learning"]["rejected_reasons"]
                rss1 = _rss_mb(daemon.pid)
                return {"flood_s": round(sent["s"], 2), "rss_before_mb": round(rss0, 1),
                        "rss_after_mb": round(rss1, 1), "rss_growth_mb": round(rss1 - rss0, 1),
                        "refit_running": st["learning"]["refit_running"],
                        "max_waiting_seen": st["learning"]["waiting_outcomes"],
                        "outcomes_accounted": {k: after.get(k, 0) - before.get(k, 0) for k in after
                                               if after.get(k, 0) - before.get(k, 0)},
                        "latency_during": _latency(col.beliefs_of(f"{name}-during")),
                        "dropped": st["counters"]["dropped"]}

            episode("baseline")
            result["latency_baseline"] = _latency(col.beliefs_of("baseline"))
            # Two told outcomes start a refit, which the hook holds.
            for k in range(2):
                name = f"told-{k}"
                episode(name, 40)
                s.put(keys.outcome, wire.pack({"v": 1, "episode": name, "label": ("widen", "heighten")[(seq[0] - 1) % 2]}),
                      **block)
            wait(lambda st: st["learning"]["refit_running"], timeout=60)
            # The child computes its refit and gate for a few seconds, then holds: an
            # episode without the flood first, the one with it after.
            time.sleep(8.0)
            episode("held-quiet")
            result["latency_refit_held_no_flood"] = _latency(col.beliefs_of("held-quiet"))
            result["during_refit"] = phase("refit")
            hold.unlink()
            wait(lambda st: not st["learning"]["refit_running"], timeout=120)
            result["outside_refit"] = phase("idle")
            result["learning"] = {k: v for k, v in status()["learning"].items()
                                  if k in ("refits", "refits_refused", "learnt", "rejected", "expired")}
    finally:
        daemon.stop()
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="8,16,24,32", help="kept episodes to refit ('' : skip)")
    p.add_argument("--flood", type=int, default=50_000, help="outcomes for unknown ids (0: skip the daemon part)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / time.strftime("%Y-%m-%d", time.gmtime())
                                        / "learning-gate.json"))
    args = p.parse_args()
    doc: dict[str, Any] = {"machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
                           "refit": refit_costs([int(x) for x in args.sizes.split(",")]) if args.sizes else []}
    if args.flood:
        with tempfile.TemporaryDirectory(prefix="flexstate-lg-") as tmp:
            doc["flood"] = flood(args.flood, Path(tmp))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
