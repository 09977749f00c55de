"""Soak with faults: 1 kHz frames through the secured router for a while, faults on a schedule.

    python bench/soak.py [--minutes 10] [--interval 20] [--model FILE] [--out bench/results/<today>/soak.json]

Real processes only: a `flexstate router` (router.json5 from `flexstate keys`: mutual TLS,
access control), `flexstate serve` (daemon.json5), a camera sender (camera.json5, this script
with ``--sender``: episodes of a sequence each, frames at ``--rate``), subscribers
(viewer.json5, this script with ``--subscriber``), and this process as the controller
(controller.json5: status, decisions). The run is cut into intervals; each begins with one
fault, in turn:

- ``steady``           no fault
- ``subscribers``      subscribers come and go (several processes, a few seconds each)
- ``slow_subscriber``  one subscriber that takes 5 ms over each belief (it cannot keep up)
- ``camera_kill``      the sender SIGKILLed mid-episode, restarted 1 s later
- ``router_kill``      the router SIGKILLed, restarted 2 s later on the same port (``--router-down``)
- ``daemon_kill``      the daemon SIGKILLed mid-episode, restarted 1 s later (as a supervisor would)

At an interval's end the sender pauses after its episode, the daemon settles, and its
counters are read. Checks (``checks`` in the JSON; ``--check`` exits 1 unless all hold):

- ``daemon_back_after_router``: after each router restart the same daemon process answers
  again, by itself; ``daemon_back_after_kill``: each restarted daemon answers.
- ``accounting``: for every interval ``sent = processed + decimated + dropped + rejected +
  lost_in_transit`` with ``lost_in_transit >= 0`` (never more counted than sent) and nothing
  pending, and every status answer's own identity holding (``received = processed +
  decimated + dropped + bad + outside_episode + pending``). Frames travel with Zenoh's
  default congestion control (DROP, as a camera's should), so a loaded machine may lose a
  few even where the fault leaves the frame path alone (steady, subscribers, slow
  subscriber): ``clean_path`` reports them, beside the holes the daemon saw (``seq_gaps``).
- ``finals``: every episode the sender began got a final decision, except those cut by a
  daemon kill (open at the kill, begun while it was down, or ended less than 1 s before it,
  its end not yet applied) and those that began while the router was down (both listed).
- ``rss_flat``: each daemon's resident set grows by less than ``--rss-slack`` MB from 30 s
  after its start to its end.

The sender's count of frames put lives in a memory-mapped file, so it is exact even for a
sender that was SIGKILLed.
"""

from __future__ import annotations

import argparse
import json
import math
import mmap
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from procstat import rss_mb

REPO = Path(__file__).resolve().parents[1]
FAULTS = ("steady", "subscribers", "slow_subscriber", "camera_kill", "router_kill", "daemon_kill")
CLEAN_PATH = ("steady", "subscribers", "slow_subscriber")   # faults that leave the frames alone
PREFIX = "soak"
END_MARGIN_S = 1.0

# The sender's shared state: frames put, episodes begun, paused, in an episode, episode index,
# ready (its signal handlers are in place: a SIGUSR1 before that would end the process).
STATE = struct.Struct("<qqqqqq")
FIELDS = ("sent", "episodes", "paused", "in_episode", "index", "ready")


class SenderState:
    def __init__(self, path: Path, create: bool = False) -> None:
        if create:
            path.write_bytes(bytes(STATE.size))
        self._f = open(path, "r+b")
        self._m = mmap.mmap(self._f.fileno(), STATE.size)

    def read(self) -> dict[str, int]:
        return dict(zip(FIELDS, STATE.unpack_from(self._m), strict=True))

    def write(self, **kw: int) -> None:
        d = self.read()
        d.update(kw)
        STATE.pack_into(self._m, 0, *(d[f] for f in FIELDS))


# -- the camera sender (a subprocess) -------------------------------------------------------------
def sender_main(conf_path: str, cam: str, frames_path: str, state_path: str, log_path: str,
                run: int, rate: float) -> None:
    import zenoh

    from flexstate_clients import wire
    from flexstate_clients.wire import Keys

    keys = Keys(PREFIX, cam)
    seqs = np.load(frames_path)                   # (S, T, H, W) uint8
    payloads = [[f.tobytes() for f in s] for s in seqs]
    H, W = seqs.shape[2:]
    state = SenderState(Path(state_path))
    pause = threading.Event()
    stop = threading.Event()
    signal.signal(signal.SIGUSR1, lambda *_: pause.set())
    signal.signal(signal.SIGUSR2, lambda *_: pause.clear())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    state.write(ready=1)
    log = open(log_path, "a", buffering=1)
    period = 1.0 / rate
    with zenoh.open(zenoh.Config.from_file(conf_path)) as session:
        frames = session.declare_publisher(keys.frames)
        episodes = session.declare_publisher(keys.episode, congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 60
        while not frames.matching_status.matching and time.monotonic() < t_end and not pause.is_set():
            time.sleep(0.01)
        k, sent, seq = 0, 0, 0
        while not stop.is_set():
            if pause.is_set():
                state.write(paused=1)
                while pause.is_set() and not stop.is_set():
                    time.sleep(0.01)
                state.write(paused=0)
                continue
            ep = f"r{run}-e{k}"
            s = k % len(payloads)
            log.write(json.dumps({"episode": ep, "run": run, "t_start": time.time()}) + "\n")
            state.write(episodes=k + 1, in_episode=1, index=k)
            episodes.put(wire.episode_msg("start", ep, time.time_ns(), label="soak"))
            next_t = time.perf_counter()
            for payload in payloads[s]:
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                # Counted before the put: a SIGKILL between the two shows as one frame lost,
                # never as more frames processed than sent.
                sent += 1
                state.write(sent=sent)
                frames.put(payload, attachment=wire.frame_meta(seq, time.time_ns(), H, W))
                seq += 1
            episodes.put(wire.episode_msg("end", ep, time.time_ns(), label="soak"))
            state.write(in_episode=0)
            log.write(json.dumps({"episode": ep, "t_end": time.time(), "frames": len(payloads[s])}) + "\n")
            k += 1


# -- subscribers (subprocesses) ---------------------------------------------------------------------
def subscriber_main(conf_path: str, cam: str, stay_s: float, slow_ms: float, out: str) -> None:
    import zenoh
    from zenoh import ext

    from flexstate_clients.wire import Keys

    keys = Keys(PREFIX, cam)
    got = {"beliefs": 0, "decisions": 0}

    def on_belief(sample: Any) -> None:
        got["beliefs"] += 1
        if slow_ms:
            time.sleep(slow_ms / 1e3)

    def on_decision(sample: Any) -> None:
        got["decisions"] += 1

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(zenoh.Config.from_file(conf_path)) as session:
        session.declare_subscriber(keys.belief, on_belief)
        ext.declare_advanced_subscriber(session, keys.decision, on_decision,
                                        history=ext.HistoryConfig(detect_late_publishers=True, max_samples=8),
                                        recovery=ext.RecoveryConfig(heartbeat=True))
        stop.wait(stay_s)
    Path(out).write_text(json.dumps(got))


# -- the orchestrator -------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    from importlib.metadata import version

    info: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform(),
                            "eclipse-zenoh": version("eclipse-zenoh"), "load_average_start": list(os.getloadavg())}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        info["cpu"] = fields.get("Model name", "?").strip()
        info["cores"] = int(fields.get("CPU(s)", "0").strip() or 0)
    except (OSError, subprocess.CalledProcessError):
        info["cpu"], info["cores"] = platform.processor() or "?", os.cpu_count()
    return info


class Soak:
    def __init__(self, args: argparse.Namespace, tmp: Path) -> None:
        self.args, self.tmp = args, tmp
        self.cam = "cam0"
        self.keys_dir = tmp / "keys"
        self.port = 0
        self.router: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.sender: subprocess.Popen | None = None
        self.sender_state: SenderState | None = None
        self.sender_run = 0
        self.sender_log = tmp / "episodes.jsonl"
        self.others: list[subprocess.Popen] = []
        self.daemons: list[dict[str, Any]] = []     # one per daemon process: pid, start, rss samples
        self.snapshots_ok = True
        self.bad_snapshots: list[dict[str, Any]] = []
        self.finals: dict[str, dict[str, Any]] = {}
        self.router_down: list[tuple[float, float]] = []
        self.daemon_down: list[tuple[float, float]] = []
        self.events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.sender_died = False

    # processes
    def _log(self, name: str) -> Any:
        return open(self.tmp / f"{name}.log", "ab")

    def start_router(self) -> None:
        self.router = subprocess.Popen([sys.executable, "-m", "flexstate_service.router", "-c",
                                        str(self.keys_dir / "router.json5")],
                                       stdout=self._log("router"), stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            if self.router.poll() is not None:
                raise RuntimeError("the router exited: " + (self.tmp / "router.log").read_text()[-2000:])
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("the router did not listen")

    def start_daemon(self) -> None:
        from flexstate_clients._daemon_proc import DaemonProcess

        cmd = ["--prefix", PREFIX, "--cam", self.cam,
               "--zenoh-config", str(self.keys_dir / "daemon.json5"), "--decision-history", "4096",
               "--preview-hz", "0"]
        if self.args.model:
            cmd += ["--model", str(self.args.model)]
        if self.args.stride:
            cmd += ["--stride", str(self.args.stride)]
        self.daemon = DaemonProcess(cmd, self.tmp / "daemon.log").proc
        self.daemons.append({"pid": self.daemon.pid, "t_start": time.time(), "rss": []})

    def start_sender(self) -> None:
        self.sender_run += 1
        state_path = self.tmp / f"sender-{self.sender_run}.state"
        self.sender_state = SenderState(state_path, create=True)
        self.sender = subprocess.Popen(
            [sys.executable, __file__, "--sender", str(self.keys_dir / "camera.json5"), self.cam,
             str(self.tmp / "frames.npy"), str(state_path), str(self.sender_log), str(self.sender_run),
             str(self.args.rate)], stdout=self._log("sender"), stderr=subprocess.STDOUT)
        t_end = time.monotonic() + 60
        while self.sender_state.read()["ready"] == 0:
            if self.sender.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError("the sender did not start: " + (self.tmp / "sender.log").read_text()[-2000:])
            time.sleep(0.01)

    def start_subscriber(self, stay_s: float, slow_ms: float = 0.0) -> subprocess.Popen:
        out = self.tmp / f"sub-{len(self.others)}.json"
        p = subprocess.Popen([sys.executable, __file__, "--subscriber", str(self.keys_dir / "viewer.json5"),
                              self.cam, str(stay_s), str(slow_ms), str(out)],
                             stdout=self._log("subscribers"), stderr=subprocess.STDOUT)
        self.others.append(p)
        return p

    # the controller's view
    def status(self, session: Any, timeout: float = 1.0) -> dict[str, Any] | None:
        from flexstate_clients import wire
        from flexstate_clients.wire import Keys

        for reply in session.get(Keys(PREFIX, self.cam).status, timeout=timeout):
            if reply.ok is not None:
                st = wire.check_status(reply.ok.payload.to_bytes())
                c = st["counters"]
                total = (c["processed"] + c["decimated"] + c["dropped"] + c["bad"] + c["outside_episode"]
                         + c["pending"])
                if total != c["received"]:
                    self.snapshots_ok = False
                    self.bad_snapshots.append(c)
                return st
        return None

    def wait_status(self, session: Any, timeout: float, pid: int | None = None) -> dict[str, Any] | None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            st = self.status(session, 0.5)
            if st is not None:
                return st
            time.sleep(0.1)
        return None

    def on_decision(self, sample: Any) -> None:
        from flexstate_clients import wire

        try:
            d = wire.check_decision(sample.payload.to_bytes())
        except wire.WireError:
            return
        if d["kind"] == "final":
            with self._lock:
                self.finals.setdefault(d["episode"], d)

    def query_decisions(self, session: Any) -> None:
        import zenoh

        from flexstate_clients.wire import Keys

        for reply in session.get(Keys(PREFIX, self.cam).decision, consolidation=zenoh.ConsolidationMode.NONE,
                                 timeout=2.0):
            if reply.ok is not None:
                self.on_decision(reply.ok)

    def sample_rss(self) -> None:
        while not self._stop.wait(1.0):
            d = self.daemons[-1] if self.daemons else None
            if d is not None and self.daemon is not None and self.daemon.pid == d["pid"]:
                rss = rss_mb(d["pid"])
                if not math.isnan(rss):
                    d["rss"].append((round(time.time() - d["t_start"], 1), round(rss, 1)))

    def pause_sender(self) -> None:
        if self.sender is None or self.sender.poll() is not None:
            self.sender_died = True
            return
        self.sender.send_signal(signal.SIGUSR1)
        t_end = time.monotonic() + 10
        while self.sender_state.read()["paused"] == 0 and time.monotonic() < t_end:
            time.sleep(0.01)

    def resume_sender(self) -> None:
        if self.sender is not None and self.sender.poll() is None:
            self.sender.send_signal(signal.SIGUSR2)
            t_end = time.monotonic() + 5     # until it runs again, or a pause would see the old flag
            while self.sender_state.read()["paused"] == 1 and time.monotonic() < t_end:
                time.sleep(0.005)

    def sender_sent(self) -> int:
        return self.sender_state.read()["sent"] if self.sender_state else 0

    # the run
    def run(self) -> dict[str, Any]:
        import zenoh
        from zenoh import ext

        from flexstate_clients.wire import Keys
        from flexstate_clients.zenoh_args import free_port
        from flexstate_service.security import write_deployment

        a = self.args
        self.port = free_port()
        write_deployment(self.keys_dir, f"tls/127.0.0.1:{self.port}", prefix=PREFIX)
        if a.shm == "on":     # flexstate keys writes it off
            for conf in self.keys_dir.glob("*.json5"):
                lines = conf.read_text().splitlines()
                doc = json.loads("\n".join(ln for ln in lines if not ln.startswith("//")))
                doc["transport"]["shared_memory"] = {"enabled": True}
                conf.write_text(json.dumps(doc, indent=2) + "\n")
        np.save(self.tmp / "frames.npy", make_frames(a))
        info = machine()
        self.start_router()
        self.start_daemon()
        rss_thread = threading.Thread(target=self.sample_rss, daemon=True)
        rss_thread.start()
        intervals: list[dict[str, Any]] = []
        faults: list[dict[str, Any]] = []
        with zenoh.open(zenoh.Config.from_file(str(self.keys_dir / "controller.json5"))) as session:
            ext.declare_advanced_subscriber(session, Keys(PREFIX, self.cam).decision, self.on_decision,
                                            history=ext.HistoryConfig(detect_late_publishers=True),
                                            recovery=ext.RecoveryConfig(heartbeat=True))
            base = self.wait_status(session, 120)
            if base is None:
                raise RuntimeError("the daemon never answered: " + (self.tmp / "daemon.log").read_text()[-3000:])
            self.start_sender()
            n_intervals = max(1, int(round(a.minutes * 60 / a.interval)))
            t0 = time.time()
            base_counters = base["counters"]
            base_sent = 0
            for i in range(n_intervals):
                fault = FAULTS[i % len(FAULTS)] if not a.faults else a.faults[i % len(a.faults)]
                t_start = time.time()
                pieces: list[dict[str, int]] = []        # daemon counter deltas, one per daemon process
                sent = 0                                  # frames put in this interval, over senders
                fault_at = t_start + a.interval * 0.4
                time.sleep(max(0.0, fault_at - time.time()))
                record: dict[str, Any] = {"interval": i, "fault": fault, "t": round(time.time() - t0, 1)}
                if fault == "subscribers":
                    for _ in range(3):
                        self.start_subscriber(stay_s=min(3.0, a.interval * 0.2))
                        time.sleep(min(1.0, a.interval * 0.05))
                elif fault == "slow_subscriber":
                    self.start_subscriber(stay_s=a.interval * 0.5, slow_ms=5.0)
                elif fault == "camera_kill":
                    st = self.sender_state.read()
                    self.sender.kill()
                    self.sender.wait()
                    record.update(mid_episode=bool(st["in_episode"]), episode_index=st["index"])
                    sent += self.sender_sent() - base_sent
                    time.sleep(1.0)
                    self.start_sender()
                    base_sent = 0
                elif fault == "router_kill":
                    pid_before = self.daemon.pid
                    t_kill = time.time()
                    self.router.kill()
                    self.router.wait()
                    time.sleep(a.router_down)
                    self.start_router()
                    st = self.wait_status(session, 60)
                    t_back = time.time()
                    self.router_down.append((t_kill, t_back + 1.0))
                    record.update(router_down_s=round(t_back - t_kill, 2), daemon_answered=st is not None,
                                  same_daemon=self.daemon.pid == pid_before and self.daemon.poll() is None)
                elif fault == "daemon_kill":
                    pre = self.status(session, 1.0)
                    st = self.sender_state.read()
                    t_kill = time.time()
                    self.daemon.kill()
                    self.daemon.wait()
                    record.update(mid_episode=bool(st["in_episode"]), sender_episode=f"r{self.sender_run}-e{st['index']}")
                    if pre is not None:
                        pieces.append(_delta(pre["counters"], base_counters))
                        # Frames it held (pending) died with it: lost, not processed.
                    time.sleep(1.0)
                    self.start_daemon()
                    back = self.wait_status(session, 120)
                    t_back = time.time()
                    self.daemon_down.append((t_kill, t_back))
                    record.update(daemon_down_s=round(t_back - t_kill, 2), daemon_answered=back is not None,
                                  pre_kill_status=pre is not None)
                    base_counters = _zero()
                faults.append(record)
                time.sleep(max(0.0, t_start + a.interval - time.time()))
                # The interval's end: the sender pauses after its episode, the daemon settles.
                self.pause_sender()
                time.sleep(a.settle)
                end = self.wait_status(session, 30)
                self.query_decisions(session)
                sent += self.sender_sent() - base_sent
                base_sent = self.sender_sent()
                if end is not None:
                    pieces.append(_delta(end["counters"], base_counters))
                    base_counters = end["counters"]
                row = _interval_row(i, fault, sent, pieces, end)
                row["t_end"] = round(time.time() - t0, 1)
                intervals.append(row)
                print(_row_line(row), flush=True)
                if i + 1 < n_intervals:
                    self.resume_sender()
            # The end: the sender is paused after its last episode; the decisions once more.
            self.query_decisions(session)
            time.sleep(1.0)
        self._stop.set()
        for p in (self.sender, *self.others):
            if p is not None and p.poll() is None:
                p.terminate()
        daemon_rc = _stop(self.daemon)
        router_rc = _stop(self.router)
        for p in self.others:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        info["load_average_end"] = list(os.getloadavg())
        return self.report(info, intervals, faults, daemon_rc, router_rc)

    def report(self, info: dict[str, Any], intervals: list[dict[str, Any]], faults: list[dict[str, Any]],
               daemon_rc: int, router_rc: int) -> dict[str, Any]:
        a = self.args
        starts, ends = {}, {}
        for line in self.sender_log.read_text().splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue                                    # a line cut by a SIGKILL
            if "t_start" in d:
                starts[d["episode"]] = d["t_start"]
            else:
                ends[d["episode"]] = d["t_end"]
        missing = sorted(set(starts) - set(self.finals), key=lambda e: starts[e])
        cut_by_daemon, router_down, unexplained = [], [], []
        for ep in missing:
            t_s, t_e = starts[ep], ends.get(ep, starts[ep] + 10.0)
            # Cut by a daemon kill: alive at the kill, begun while it was down, or ended less
            # than END_MARGIN_S before it (its end message not yet applied: the daemon orders
            # an end with the frames, up to 50 ms after it arrives, later on a busy machine).
            if any(t_s <= b and t_e >= k - END_MARGIN_S for k, b in self.daemon_down):
                cut_by_daemon.append(ep)
            elif any(k <= t_s <= b for k, b in self.router_down):
                router_down.append(ep)
            else:
                unexplained.append(ep)
        reasons: dict[str, int] = {}
        for d in self.finals.values():
            reasons[d.get("reason", "?")] = reasons.get(d.get("reason", "?"), 0) + 1
        rss = []
        for d in self.daemons:
            samples = [r for t, r in d["rss"] if t >= 30.0]
            rss.append({"pid": d["pid"], "samples": len(d["rss"]),
                        "mb_at_30s": samples[0] if samples else None, "mb_end": samples[-1] if samples else None,
                        "mb_max": max(samples) if samples else None,
                        "growth_mb": round(samples[-1] - samples[0], 1) if len(samples) > 1 else None,
                        "per_10s": [r for t, r in d["rss"][::10]]})
        checks = {
            "daemon_back_after_router": all(f.get("daemon_answered") and f.get("same_daemon")
                                            for f in faults if f["fault"] == "router_kill"),
            "daemon_back_after_kill": all(f.get("daemon_answered") for f in faults if f["fault"] == "daemon_kill"),
            "accounting": self.snapshots_ok and all(r["accounted"] for r in intervals),
            "finals": not unexplained,
            "sender_alive": not self.sender_died,   # only ever killed on purpose
            "rss_flat": all(r["growth_mb"] is None or r["growth_mb"] < a.rss_slack for r in rss),
            "daemon_exit_0": daemon_rc == 0,
            "router_exit_0": router_rc == 0,
        }
        clean = [r for r in intervals if r["fault"] in CLEAN_PATH]
        clean_path = {"sent": sum(r["sent"] for r in clean), "lost_in_transit": sum(r["lost_in_transit"] for r in clean),
                      "seq_gaps": sum(r["seq_gaps"] for r in clean), "dropped": sum(r["dropped"] for r in clean)}
        return {"machine": info, "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
                "intervals": intervals, "faults": faults, "clean_path": clean_path,
                "episodes": {"begun": len(starts), "final_decisions": len(set(starts) & set(self.finals)),
                             "final_reasons": reasons, "cut_by_daemon_kill": cut_by_daemon,
                             "began_while_router_down": router_down, "without_final_unexplained": unexplained},
                "daemon_rss": rss, "bad_status_snapshots": self.bad_snapshots[:5], "checks": checks,
                "ok": all(checks.values())}


COUNTERS = ("received", "processed", "decimated", "dropped", "bad", "outside_episode", "pending", "seq_gaps")


def _zero() -> dict[str, int]:
    return dict.fromkeys(COUNTERS, 0)


def _delta(now: dict[str, Any], base: dict[str, Any]) -> dict[str, int]:
    return {k: int(now.get(k, 0)) - int(base.get(k, 0)) for k in COUNTERS}


def _interval_row(i: int, fault: str, sent: int, pieces: list[dict[str, int]],
                  end: dict[str, Any] | None) -> dict[str, Any]:
    tot = {k: sum(p[k] for p in pieces) for k in COUNTERS}
    rejected = tot["bad"] + tot["outside_episode"]
    counted = tot["processed"] + tot["decimated"] + tot["dropped"] + rejected
    lost = sent - counted
    pending_end = end["counters"]["pending"] if end else None
    ok = end is not None and pending_end == 0 and lost >= 0
    return {"interval": i, "fault": fault, "sent": sent, "received": tot["received"], "processed": tot["processed"],
            "decimated": tot["decimated"], "dropped": tot["dropped"], "rejected": rejected,
            "lost_in_transit": lost, "seq_gaps": tot["seq_gaps"], "pending_at_end": pending_end,
            "accounted": ok}


def _row_line(r: dict[str, Any]) -> str:
    return (f"[{r['t_end']:7.1f} s] {r['fault']:<16} sent {r['sent']:>6}  processed {r['processed']:>6}  "
            f"decimated {r['decimated']:>6}  dropped {r['dropped']:>4}  rejected {r['rejected']:>4}  "
            f"lost {r['lost_in_transit']:>5} (holes {r['seq_gaps']})  {'ok' if r['accounted'] else 'NOT ACCOUNTED'}")


def _stop(p: subprocess.Popen | None) -> int:
    from flexstate_clients._daemon_proc import stop_process

    return 0 if p is None else stop_process(p, timeout=20)


def make_frames(args: argparse.Namespace) -> np.ndarray:
    """(S, T, H, W) uint8: ``--frames-npy``, or cloth-like 256x256 sequences (bench/frames.py)."""
    if args.frames_npy:
        return np.load(args.frames_npy)
    sys.path.insert(0, str(REPO / "bench"))
    from frames import cloth_sequence

    return np.stack([cloth_sequence(act, args.episode_frames, 256, seed=100 + i)
                     for i, act in enumerate(("success", "failure", "success", "failure"))])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--interval", type=float, default=20.0, help="seconds per interval (default 20)")
    p.add_argument("--rate", type=float, default=1000.0, help="frames per second (default 1000)")
    p.add_argument("--episode-frames", type=int, default=500)
    p.add_argument("--model", type=Path, help="model file (default: the shipped dynamic model)")
    p.add_argument("--stride", type=int, help="the daemon's --stride (default: the model's)")
    p.add_argument("--frames-npy", type=Path, help="(S, T, H, W) uint8 sequences to send, in the model's frame shape")
    p.add_argument("--faults", type=lambda s: s.split(","), help=f"the schedule (default {','.join(FAULTS)})")
    p.add_argument("--shm", choices=["on", "off"], default="off",
                   help="Zenoh's shared memory for large payloads on this host (default off, as "
                        "flexstate keys writes the configs; on: Zenoh's own default)")
    p.add_argument("--router-down", type=float, default=2.0, help="seconds the router stays dead (default 2)")
    p.add_argument("--settle", type=float, default=1.5, help="seconds between the sender's pause and the count")
    p.add_argument("--rss-slack", type=float, default=20.0, help="MB a daemon's resident set may grow")
    p.add_argument("--out", type=Path,
                   default=REPO / "bench" / "results" / time.strftime("%Y-%m-%d", time.gmtime()) / "soak.json")
    p.add_argument("--keep", type=Path, help="keep the logs in this directory")
    p.add_argument("--check", action="store_true", help="exit 1 unless every check holds")
    p.add_argument("--sender", nargs=7, help=argparse.SUPPRESS)
    p.add_argument("--subscriber", nargs=5, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.sender:
        c, cam, fr, st, lg, run, rate = args.sender
        sender_main(c, cam, fr, st, lg, int(run), float(rate))
        return 0
    if args.subscriber:
        c, cam, stay, slow, out = args.subscriber
        subscriber_main(c, cam, float(stay), float(slow), out)
        return 0
    if args.faults:
        unknown = [f for f in args.faults if f not in FAULTS]
        if unknown:
            p.error(f"--faults: unknown {', '.join(unknown)}; choose from {', '.join(FAULTS)}")
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        tmp_ctx = None
        tmp = args.keep
    else:
        tmp_ctx = tempfile.TemporaryDirectory(prefix="flexstate-soak-")
        tmp = Path(tmp_ctx.name)
    def interrupted(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    for sig in (signal.SIGINT, signal.SIGTERM):      # the children are ended in the finally below
        signal.signal(sig, interrupted)
    try:
        soak = Soak(args, tmp)
        try:
            result = soak.run()
        finally:
            for proc in (soak.sender, soak.daemon, soak.router, *soak.others):
                if proc is not None and proc.poll() is None:
                    proc.kill()
    finally:
        if tmp_ctx is not None:
            tmp_ctx.cleanup()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({"checks": result["checks"], "episodes": {k: (v if not isinstance(v, list) else len(v))
                                                             for k, v in result["episodes"].items()}}, indent=2))
    print(f"wrote {args.out}")
    return 0 if (result["ok"] or not args.check) else 1


if __name__ == "__main__":
    sys.exit(main())
