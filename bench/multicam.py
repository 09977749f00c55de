"""Many cameras in one daemon: ``flexstate serve --cam cam0,...`` fed at 1000 Hz per camera.

    python bench/multicam.py [--cams 1,2,4] [--strides 3,1] [--seconds 20] [--repeat 3]
                             [--threads auto|on|both] [--busy-poll off|on|both] [--flood HZ]
                             [--profile DIR] [--baseline CHECKOUT] [--out FILE]

Each run starts one daemon serving N cameras (the shipped ``dynamic`` model, 256x256) and N
``flexstate replay`` processes, one per camera (``--cam camK``), each sending the same two
simulated 1000 fps sequences in a loop at 1000 Hz. Per camera it reads the replay's report:
every frame accounted for (``sent = processed + decimated + dropped + rejected +
lost_in_transit``), every sequence given a final decision, capture -> belief latency (p50,
p99, max, as the replay client receives the beliefs). Per run: the daemon's CPU (cores, from
/proc), the replays' CPU, the daemon's resident set idle (every camera declared, no frame
yet) and at the end, and the machine's load average before and after (other jobs share the
machine: the load says how much).

Beside the sender, a process of its own subscribes to every camera's beliefs (the
independent subscriber: its capture -> belief latency is reported beside the sender's).
``--flood HZ`` adds a process sending 1x1 frames on the last camera's key (0: as fast as it
goes); the run's totals and worst-camera latencies are then the other cameras'.
``--profile DIR`` stamps the daemon's hot path (bench/multicam_profile.py: where a frame
waits) and writes one JSON per run there.

By default the daemon's one pipeline thread serves every camera (arrival order, a share
each); ``--threads on|both`` runs the old way, a pipeline thread per camera
(``serve --thread-per-camera``), instead or beside it, to measure one against the other. ``--idle-rss 1,2,4,8`` (default) measures the resident
set of an idle daemon with that many cameras, and with every camera's ring written once
(what a camera costs once it has run: its ring is preallocated but its pages are only
touched by frames).

Results: JSON with every run (``--out``, default bench/results/multicam.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from procstat import cpu_s, rss_mb

from flexstate_clients._daemon_proc import DaemonProcess, stop_process

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
SEQ_FRAMES = 384        # one simulated dynamic sequence at 1000 fps


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _start_daemon(endpoint: str, prefix: str, cams: list[str], stride: int, busy_poll: bool,
                  thread_per_camera: bool | None, log: Path, extra: Sequence[str] = (),
                  profile: Path | None = None, nice: int = 0, code: Path | None = None) -> DaemonProcess:
    """``flexstate serve`` as the product starts it (``_daemon_proc.DaemonProcess``). With
    ``profile``, the same command through bench/multicam_profile.py (its stamps installed
    before ``serve`` runs, written to ``profile`` at exit). ``nice``: an increment, set on
    the child as soon as it exists (before it starts any thread, which inherit it). ``code``:
    another checkout of this repository whose daemon runs instead (its packages first on
    the path, ahead of the editable install: ``--baseline``)."""
    args = ["--listen", endpoint, "--prefix", prefix, "--cam", ",".join(cams), "--stride", str(stride),
            "--log-level", "warning", *(["--busy-poll"] if busy_poll else []),
            *(["--thread-per-camera"] if thread_per_camera else []), *extra]
    path = [str(code / d) for d in ("models", "clients", "service")] if code is not None else []
    env: dict[str, str] = {}
    if profile is not None:
        path.append(str(BENCH))
        env["FLEXSTATE_PROFILE_OUT"] = str(profile)
    if path:
        env["PYTHONPATH"] = os.pathsep.join([*path, *filter(None, [os.environ.get("PYTHONPATH")])])
    d = DaemonProcess(args, log, env=dict(os.environ, **env) if env else None,
                      module="flexstate_service.serve" if profile is None else "multicam_profile")
    if nice:
        os.setpriority(os.PRIO_PROCESS, d.pid, os.getpriority(os.PRIO_PROCESS, 0) + nice)
    return d


def _wait_serving(endpoint: str, prefix: str, cams: list[str], d: DaemonProcess, timeout: float = 60) -> None:
    """Until every camera's status answers (DaemonStartError, the daemon stopped, if not)."""
    import zenoh

    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import zenoh_config

    t_end = time.monotonic() + timeout
    with zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(","))) as s:
        for cam in cams:
            d.wait_ready(s, Keys(prefix, cam), max(1.0, t_end - time.monotonic()))


def _describe(code: Path) -> str:
    """A checkout as ``<path> @ <commit>``."""
    try:
        commit = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "?"
    return f"{code} @ {commit}"


def _threads_cpu(pids: list[int]) -> dict[str, float]:
    """CPU seconds by thread name (the kernel's ``comm``: Zenoh's runtime names its threads,
    Python's show as the program's name), summed over ``pids``' threads."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                raw = (task / "stat").read_text()
            except OSError:
                continue
            name = raw[raw.index("(") + 1: raw.rindex(")")]
            f = raw.rsplit(")", 1)[1].split()
            name = name.rstrip("0123456789-") or name
            out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / tick
    return out


def _stop(proc: subprocess.Popen | DaemonProcess) -> None:
    stop_process(proc.proc if isinstance(proc, DaemonProcess) else proc, timeout=20)


def run_one(tmp: Path, data: Path, n_cams: int, stride: int, seconds: float, busy_poll: bool,
            thread_per_camera: bool | None, sender: str = "one", daemon_args: tuple[str, ...] = (),
            nice: int = 0, profile_dir: Path | None = None, flood: float | None = None,
            label: str = "", processes: bool = False, links: str = "one",
            code: Path | None = None) -> dict[str, Any]:
    """One run. ``processes``: a daemon process per camera (what a worker process per camera
    costs and gives, without the shared memory: each its own GIL, model and libraries),
    the sender and the subscriber connected to all of them. ``code``: the daemon of another
    checkout (``--baseline``)."""
    from flexstate_clients.zenoh_args import free_port

    cams = [f"cam{k}" for k in range(n_cams)]
    groups = [[c] for c in cams] if processes else [cams]
    endpoints, prefix = [f"tcp/127.0.0.1:{free_port()}" for _ in groups], f"mc{uuid.uuid4().hex[:6]}"
    endpoint = ",".join(endpoints)
    threads = bool(thread_per_camera) and n_cams > 1 and not processes   # the daemon's default: one thread
    tag = (f"{n_cams}cams-s{stride}{f'-nice{nice}' if nice else ''}{'-busy' if busy_poll else ''}{'-threads' if threads else ''}"
           f"{'-processes' if processes else ''}{'-replays' if sender != 'one' else ''}"
           f"{'-links' if links == 'cam' and sender == 'one' else ''}"
           f"{'-flood' if flood is not None else ''}{'-baseline' if code is not None else ''}{label}")
    loops = max(1, math.ceil(seconds * 1000 / (2 * SEQ_FRAMES)))
    load0 = _load()
    daemons = []
    for k, (ep, group) in enumerate(zip(endpoints, groups, strict=True)):
        prof = None if profile_dir is None else profile_dir / f"profile-{tag}{f'-d{k}' if processes else ''}.json"
        daemons.append(_start_daemon(ep, prefix, group, stride, busy_poll, thread_per_camera,
                                     tmp / f"daemon-{tag}-{k}.log", daemon_args, prof, nice, code))
    replays: list[subprocess.Popen] = []

    def cpu_all() -> float:
        return sum(cpu_s(d.pid) for d in daemons)

    def rss_all() -> float:
        return sum(rss_mb(d.pid) for d in daemons)

    try:
        for ep, group, d in zip(endpoints, groups, daemons, strict=True):
            _wait_serving(ep, prefix, group, d)
        time.sleep(1.0)
        rss_idle, cpu0 = rss_all(), cpu_all()
        threads0 = _threads_cpu([d.pid for d in daemons])
        # An independent subscriber: a process of its own that only receives the beliefs.
        listener = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "_listen", endpoint, prefix,
                                     ",".join(cams), str(tmp / f"listen-{tag}.json")],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert listener.stdout is not None and listener.stdout.readline().strip() == "ready"
        flooder = None
        if flood is not None:
            # 1x1 frames on the last camera's key, as fast as one sender goes (flood=0) or at a rate.
            flooder = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "_flood", endpoint, prefix,
                                        cams[-1], str(flood), str(seconds + 30)],
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            assert flooder.stdout is not None and flooder.stdout.readline().strip() == "ready"
            time.sleep(1.0)
        t0 = time.monotonic()
        if sender == "one":
            with open(tmp / f"sender-{tag}.log", "w") as out:
                replays.append(subprocess.Popen(
                    [sys.executable, str(Path(__file__).resolve()), "_send", endpoint, prefix, ",".join(cams),
                     str(data), str(loops), "1000", str(tmp / f"report-{tag}.json"), links],
                    stdout=out, stderr=subprocess.STDOUT))
        elif sender == "replay-cams":
            # ``flexstate replay --cams``: one process, one schedule, every camera (its report).
            with open(tmp / f"replay-{tag}.log", "w") as out:
                replays.append(subprocess.Popen(
                    [sys.executable, "-m", "flexstate_service.cli", "replay", str(data), "-e", endpoints[0],
                     "--prefix", prefix, "--cams", ",".join(cams), "--rate", "1000", "--loop", str(loops),
                     "--report", str(tmp / f"report-{tag}.json"), "--quiet",
                     "--connect-timeout", "30", "--settle", "5"],
                    stdout=out, stderr=subprocess.STDOUT))
        else:
            for cam in cams:
                with open(tmp / f"replay-{tag}-{cam}.log", "w") as out:
                    replays.append(subprocess.Popen(
                        [sys.executable, "-m", "flexstate_service.cli", "replay", str(data), "-e", endpoint,
                         "--prefix", prefix, "--cam", cam, "--rate", "1000", "--loop", str(loops),
                         "--report", str(tmp / f"report-{tag}-{cam}.json"), "--quiet",
                         "--connect-timeout", "30", "--settle", "5"],
                        stdout=out, stderr=subprocess.STDOUT))
        rss = [rss_idle]
        last_cpu: dict[int, float] = {}    # the senders' CPU, read while they live
        while any(r.poll() is None for r in replays):
            time.sleep(1.0)
            if all(d.poll() is None for d in daemons):
                rss.append(rss_all())
            for r in replays:
                if r.poll() is None:
                    last_cpu[r.pid] = cpu_s(r.pid)
        wall = time.monotonic() - t0
        cpu_daemon = cpu_all() - cpu0 if all(d.poll() is None for d in daemons) else float("nan")
        threads1 = _threads_cpu([d.pid for d in daemons])
        replay_cpu = sum(last_cpu.values())
        flood_sent = None
        if flooder is not None:
            flooder.terminate()
            out_text, _ = flooder.communicate(timeout=20)
            flood_sent = json.loads(out_text.strip().splitlines()[-1])
        listener.terminate()
        listener.wait(20)
        independent = json.loads((tmp / f"listen-{tag}.json").read_text())
    finally:
        for r in replays:
            _stop(r)
        for d in daemons:
            _stop(d)
    for r in replays:
        if r.returncode != 0:
            logs = sorted(tmp.glob(f"*-{tag}*.log"))
            raise RuntimeError(f"sender failed ({r.returncode}): "
                               + " | ".join(x.read_text(errors="replace")[-800:] for x in logs))
    per_cam = []
    if sender == "one":
        per_cam = json.loads((tmp / f"report-{tag}.json").read_text())["cams"]
    elif sender == "replay-cams":
        rep = json.loads((tmp / f"report-{tag}.json").read_text())
        for cam in cams:
            c = rep["cams"][cam]
            seqs = [x for x in rep["sequences"] if x.get("cam") == cam]
            per_cam.append({
                "cam": cam, "sent": c["sent"], "processed": c["processed"], "decimated": c["decimated"],
                "dropped": c["dropped"], "rejected": c["rejected"], "lost_in_transit": c["lost_in_transit"],
                "beliefs_received": c["beliefs_received"],
                "episodes": len(seqs), "decided": sum(x["final_decision"] is not None for x in seqs),
                "latency_ms": c["latency_ms"], "daemon_latency_ms": c.get("daemon_latency_ms"),
                "achieved_hz": rep["rate"]["achieved_hz"], "send_s": rep["rate"]["send_s"]})
    else:
        for cam in cams:
            rep = json.loads((tmp / f"report-{tag}-{cam}.json").read_text())
            seqs = rep["sequences"]
            per_cam.append({
                "cam": cam, "sent": rep["sent"], "processed": rep["processed"], "decimated": rep["decimated"],
                "dropped": rep["dropped"], "rejected": rep["rejected"], "lost_in_transit": rep["lost_in_transit"],
                "beliefs_received": rep["beliefs_received"],
                "episodes": len(seqs), "decided": sum(x["final_decision"] is not None for x in seqs),
                "latency_ms": rep["latency_ms"], "daemon_latency_ms": rep["daemon_latency_ms"],
                "achieved_hz": rep["rate"]["achieved_hz"], "send_s": rep["rate"]["send_s"]})
    for c in per_cam:
        c["adds_up"] = c["sent"] == (c["processed"] + c["decimated"] + c["dropped"] + c["rejected"]
                                     + c["lost_in_transit"])
        c["independent_latency_ms"] = independent.get(c["cam"])
    if flood is not None:
        per_cam[-1]["flooded"] = True   # its counts include the flood's frames (rejected)
    send_s = max(c["send_s"] for c in per_cam)
    judged = [c for c in per_cam if not c.get("flooded")]   # under a flood: the other cameras
    p99 = max(c["latency_ms"]["p99"] or float("nan") for c in judged)
    p99_ind = max((c["independent_latency_ms"] or {}).get("p99") or float("nan") for c in judged)
    row = {
        "cams": n_cams, "stride": stride, "busy_poll": busy_poll,
        "pipeline": ("a daemon process per camera" if processes else "thread per camera" if threads
                     else "one thread, arrival order"),
        "pipeline_chosen_by": "daemon" if thread_per_camera is None else "bench",
        "daemon_code": "this tree" if code is None else _describe(code),
        "sender": {"one": "one process for every camera (bench)", "replay-cams": "flexstate replay --cams",
                   "replay": "flexstate replay per camera"}[sender],
        "sender_links": links if sender == "one" else "one",
        "daemon_args": list(daemon_args), "daemon_nice": nice, "seconds": seconds, "loops": loops, "wall_s": round(wall, 2),
        "sent": sum(c["sent"] for c in judged), "dropped": sum(c["dropped"] for c in judged),
        "lost_in_transit": sum(c["lost_in_transit"] for c in judged),
        "all_decided": all(c["decided"] == c["episodes"] for c in judged),
        "all_add_up": all(c["adds_up"] for c in judged),
        "p99_ms_worst_cam": p99, "p50_ms_worst_cam": max(c["latency_ms"]["p50"] or float("nan") for c in judged),
        "max_ms_worst_cam": max(c["latency_ms"]["max"] or float("nan") for c in judged),
        "independent_p99_ms_worst_cam": p99_ind, "flood": flood_sent,
        "daemon_cpu_cores": round(cpu_daemon / send_s, 3),
        "daemon_threads_cores": {k: round((v - threads0.get(k, 0.0)) / send_s, 3)
                                 for k, v in sorted(threads1.items()) if v - threads0.get(k, 0.0) > 0}, "sender_cpu_cores": round(replay_cpu / send_s, 3),
        "daemon_rss_mb_idle": round(rss_idle, 1), "daemon_rss_mb_end": round(rss[-1], 1),
        "daemon_rss_mb_max": round(max(rss), 1), "load_before": load0, "load_after": _load(),
        "per_cam": per_cam,
    }
    print(f"{tag:28s} sent {row['sent']:7d} dropped {row['dropped']:5d} lost {row['lost_in_transit']:4d} "
          f"decided {'all' if row['all_decided'] else 'NOT all'} p50 {row['p50_ms_worst_cam']:.2f} "
          f"p99 {p99:.2f} (indep {p99_ind:.2f}) max {row['max_ms_worst_cam']:.1f} ms, daemon {row['daemon_cpu_cores']:.2f} cores, "
          f"senders {row['sender_cpu_cores']:.2f}, rss {row['daemon_rss_mb_idle']:.0f}->{row['daemon_rss_mb_end']:.0f}"
          f" MB, load {load0} -> {row['load_after']}", flush=True)
    return row


def idle_rss(tmp: Path, counts: list[int]) -> list[dict[str, Any]]:
    """The resident set of a daemon serving N cameras: idle, and after each camera's ring has
    been filled once (a burst of ring_capacity frames at --rate 0, the ring then full)."""
    import numpy as np
    import zenoh

    from flexstate_clients import wire
    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import free_port, zenoh_config

    rows = []
    for n in counts:
        cams = [f"cam{k}" for k in range(n)]
        endpoint, prefix = f"tcp/127.0.0.1:{free_port()}", f"rss{uuid.uuid4().hex[:6]}"
        d = _start_daemon(endpoint, prefix, cams, 3, False, False, tmp / f"daemon-rss-{n}.log", ["--preview-hz", "0"])
        try:
            _wait_serving(endpoint, prefix, cams, d)
            time.sleep(1.0)
            idle = rss_mb(d.pid)
            # Touch every ring slot: frames inside an episode, sent faster than they are scored
            # would drop; BLOCK keeps every one, the rings fill and drain.
            frame = np.random.default_rng(0).integers(0, 255, (256, 256), np.uint8)
            with zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(","))) as s:
                for cam in cams:
                    k = Keys(prefix, cam)
                    pub = s.declare_publisher(k.frames, congestion_control=zenoh.CongestionControl.BLOCK)
                    while not pub.matching_status.matching:
                        time.sleep(0.01)
                    s.put(k.episode, wire.episode_msg("start", "fill", time.time_ns()))
                    time.sleep(0.1)
                    for i in range(600):
                        pub.put(frame.tobytes(), attachment=wire.frame_meta(i, time.time_ns(), 256, 256))
                    s.put(k.episode, wire.episode_msg("end", "fill", time.time_ns()))
                    pub.undeclare()
                time.sleep(3.0)
            used = rss_mb(d.pid)
        finally:
            _stop(d)
        rows.append({"cams": n, "rss_mb_idle": round(idle, 1), "rss_mb_after_frames": round(used, 1)})
        print(f"rss {n} cameras: idle {idle:.0f} MB, after frames {used:.0f} MB", flush=True)
    base = rows[0]
    for r in rows[1:]:
        extra = r["cams"] - base["cams"]
        r["mb_per_extra_cam_idle"] = round((r["rss_mb_idle"] - base["rss_mb_idle"]) / extra, 1)
        r["mb_per_extra_cam_after_frames"] = round((r["rss_mb_after_frames"] - base["rss_mb_after_frames"]) / extra, 1)
    return rows


# -- an independent subscriber, a flooder -----------------------------------------------------
def listen(endpoint: str, prefix: str, cams: list[str], out: Path) -> None:
    """Receive every camera's beliefs in a process of its own (not the sender's) until
    SIGTERM; write capture -> belief latency per camera (p50, p99, max, n)."""
    import signal
    import threading

    import msgpack
    import numpy as np
    import zenoh

    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import zenoh_config

    lat: dict[str, list[int]] = {c: [] for c in cams}
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())

    def on_belief(cam: str):
        arr = lat[cam]

        def cb(sample: Any) -> None:
            t = time.time_ns()
            arr.append(t - msgpack.unpackb(sample.payload.to_bytes())["t_capture_ns"])
        return cb

    with zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(","))) as s:
        subs = [s.declare_subscriber(Keys(prefix, c).belief, on_belief(c)) for c in cams]
        time.sleep(0.5)
        print("ready", flush=True)
        done.wait()
        for sub in subs:
            sub.undeclare()
    res = {}
    for c in cams:
        ms = np.asarray(lat[c], float) / 1e6
        res[c] = None if not len(ms) else {
            "p50": round(float(np.percentile(ms, 50)), 4), "p99": round(float(np.percentile(ms, 99)), 4),
            "max": round(float(ms.max()), 4), "n": int(len(ms))}
    out.write_text(json.dumps(res) + "\n")


def flood(endpoint: str, prefix: str, cam: str, rate: float, seconds: float) -> None:
    """1x1 frames with well-formed metadata on ``cam``'s frame key (congestion control DROP),
    as fast as this one process goes (rate 0) or ``rate`` a second, until SIGTERM; prints
    how many it sent and at what rate."""
    import signal

    import zenoh

    from flexstate_clients import wire
    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import zenoh_config

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    with zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(","))) as s:
        pub = s.declare_publisher(Keys(prefix, cam).frames, congestion_control=zenoh.CongestionControl.DROP)
        while not pub.matching_status.matching:
            time.sleep(0.01)
        print("ready", flush=True)
        t0 = time.monotonic()
        n = 0
        while not stop and (now := time.monotonic()) < t0 + seconds:
            if rate and n >= (now - t0) * rate:
                time.sleep(0.0005)
                continue
            pub.put(b"\0", attachment=wire.frame_meta(n, time.time_ns(), 1, 1))
            n += 1
        dt = time.monotonic() - t0
    print(json.dumps({"sent": n, "seconds": round(dt, 2), "rate_hz": round(n / dt)}), flush=True)


# -- one sender for every camera ---------------------------------------------------------------
def send_all(endpoint: str, prefix: str, cams: list[str], data: Path, loops: int, rate: float,
             report: Path, settle_s: float = 10.0, links: str = "one") -> None:
    """One process playing N cameras: every tick (1/rate s) one frame to each camera (the
    same frame, its own seq and capture stamp), each sequence wrapped in an episode on each
    camera; beliefs and decisions received per camera; the daemon's per-camera counters
    read before and after. What ``flexstate replay`` does for one camera, with one clock
    and one session for all of them (N replay processes cost ~0.4 core each here)."""
    import msgpack
    import numpy as np
    import zenoh

    from flexstate.io.data import read_frames
    from flexstate_clients import wire
    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import zenoh_config

    seqs = [(p.parent.name, p.stem, read_frames(p)) for p in sorted(data.glob("*/*.avi"))]
    keys = {cam: Keys(prefix, cam) for cam in cams}
    n_total = loops * sum(len(f) for _, _, f in seqs)
    lat = {cam: np.zeros(n_total, np.int64) for cam in cams}
    n_lat = dict.fromkeys(cams, 0)
    finals: dict[str, set[str]] = {cam: set() for cam in cams}

    def on_belief(cam: str):
        arr = lat[cam]

        def cb(sample: Any) -> None:
            t = time.time_ns()
            m = msgpack.unpackb(sample.payload.to_bytes())
            i = n_lat[cam]
            if i < len(arr):
                arr[i] = t - m["t_capture_ns"]
                n_lat[cam] = i + 1
        return cb

    def on_decision(cam: str):
        def cb(sample: Any) -> None:
            m = msgpack.unpackb(sample.payload.to_bytes())
            if m["kind"] == "final":
                finals[cam].add(m["episode"])
        return cb

    def status(s: Any, cam: str) -> dict[str, Any]:
        for r in s.get(keys[cam].status, timeout=5):
            if r.ok is not None:
                return wire.check_status(r.ok.payload.to_bytes())["counters"]
        raise RuntimeError(f"no status from {cam}")

    block = dict(congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    with zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(","))) as s:
        subs = [s.declare_subscriber(keys[c].belief, on_belief(c)) for c in cams]
        subs += [s.declare_subscriber(keys[c].decision, on_decision(c)) for c in cams]
        # links "cam": each camera's frames and episode messages on a session (a link) of its
        # own, as separate cameras would send them; "one": every camera on this one session.
        own = {c: (zenoh.open(zenoh_config(None, role="client", connect=endpoint.split(",")))
                   if links == "cam" else s) for c in cams}
        fpub = {c: own[c].declare_publisher(keys[c].frames, **block) for c in cams}
        epub = {c: own[c].declare_publisher(keys[c].episode, **block) for c in cams}
        while not all(p.matching_status.matching for p in [*fpub.values(), *epub.values()]):
            time.sleep(0.01)
        before = {c: status(s, c) for c in cams}
        episodes = []
        seq, period_ns = 0, int(1e9 / rate)
        t0 = time.perf_counter_ns()
        n = 0
        for loop in range(loops):
            for label, name, frames in seqs:
                ep = f"{name}-{loop}"
                episodes.append(ep)
                for c in cams:
                    epub[c].put(wire.episode_msg("start", ep, time.time_ns(), label))
                h, w = frames.shape[1:]
                for f in frames:
                    due = t0 + n * period_ns
                    while (delay := due - time.perf_counter_ns()) > 0:
                        time.sleep(delay / 1e9)
                    payload = f.tobytes()
                    for c in cams:
                        fpub[c].put(payload, attachment=wire.frame_meta(seq, time.time_ns(), h, w))
                    seq += 1
                    n += 1
                for c in cams:
                    epub[c].put(wire.episode_msg("end", ep, time.time_ns(), label))
        send_s = (time.perf_counter_ns() - t0) / 1e9
        t_end = time.monotonic() + settle_s
        while time.monotonic() < t_end and not all(len(finals[c]) >= len(episodes) for c in cams):
            time.sleep(0.05)
        time.sleep(0.5)
        after = {c: status(s, c) for c in cams}
        for sub in subs:
            sub.undeclare()
        for o in own.values():
            if o is not s:
                o.close()
    rows = []
    for c in cams:
        d = {k: after[c][k] - before[c][k] for k in ("received", "processed", "decimated", "dropped", "bad",
                                                    "outside_episode", "pending")}
        ms = lat[c][: n_lat[c]] / 1e6
        p50, p99 = (round(float(x), 4) for x in np.percentile(ms, [50, 99])) if len(ms) else (None, None)
        rows.append({"cam": c, "sent": n, "processed": d["processed"], "decimated": d["decimated"],
                     "dropped": d["dropped"], "rejected": d["bad"] + d["outside_episode"],
                     "pending": d["pending"], "lost_in_transit": n - d["received"],
                     "beliefs_received": int(n_lat[c]), "episodes": len(episodes),
                     "decided": len(finals[c] & set(episodes)),
                     "latency_ms": {"p50": p50, "p99": p99, "max": round(float(ms.max()), 4) if len(ms) else None,
                                    "n": int(len(ms))}, "send_s": round(send_s, 3),
                     "achieved_hz": round(n / send_s, 2)})
    report.write_text(json.dumps({"cams": rows}, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cams", default="1,2,4", help="camera counts to run (default 1,2,4)")
    p.add_argument("--strides", default="3", help="strides to run (default 3, the model's)")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of sending per run (default 20)")
    p.add_argument("--threads", choices=["auto", "off", "on", "both"], default="auto",
                   help="auto/off: the daemon's one pipeline thread for every camera; on: a pipeline "
                        "thread per camera (the old way); both: one run of each, side by side")
    p.add_argument("--busy-poll", choices=["off", "on", "both"], default="off")
    p.add_argument("--idle-rss", default="1,2,4,8", help="camera counts for the memory rows ('' = none)")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "multicam.json")
    p.add_argument("--sender", choices=["one", "replay-cams", "replay"], default="one",
                   help="one sender process for every camera (default), one `flexstate replay --cams` "
                        "for every camera (its report), or a flexstate replay per camera")
    p.add_argument("--daemon-nice", type=int, default=0, metavar="N",
                   help="start the daemon at this nice increment (negative: ahead of the machine's other jobs)")
    p.add_argument("--daemon-args", default="", help="more serve flags, e.g. '--preview-hz 0'")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="stamp the daemon's hot path (bench/multicam_profile.py) and write where frames wait to DIR")
    p.add_argument("--flood", type=float, default=None, metavar="HZ",
                   help="also flood the last camera's key with 1x1 frames (0 = as fast as one sender goes)")
    p.add_argument("--repeat", type=int, default=1, help="runs of each setting, interleaved (default 1)")
    p.add_argument("--baseline", type=Path, default=None, metavar="CHECKOUT",
                   help="also run every setting with the daemon of another checkout of this repository "
                        "(e.g. a `git worktree` of the commit before a change), just before this tree's: "
                        "the two side by side in one run")
    p.add_argument("--links", choices=["one", "cam", "both"], default="one",
                   help="the bench's sender: every camera on one Zenoh session (one link into the daemon), "
                        "a session per camera (a link each, as separate cameras), or both")
    p.add_argument("--processes", choices=["off", "on", "both"], default="off",
                   help="on: a daemon process per camera instead of one daemon (what worker processes "
                        "would cost and give); both: side by side with the one daemon")
    if argv is None and sys.argv[1:2] == ["_send"]:   # the sender subprocess
        a = sys.argv[2:]
        send_all(a[0], a[1], a[2].split(","), Path(a[3]), int(a[4]), float(a[5]), Path(a[6]),
                 links=a[7] if len(a) > 7 else "one")
        return 0
    if argv is None and sys.argv[1:2] == ["_listen"]:
        a = sys.argv[2:]
        listen(a[0], a[1], a[2].split(","), Path(a[3]))
        return 0
    if argv is None and sys.argv[1:2] == ["_flood"]:
        a = sys.argv[2:]
        flood(a[0], a[1], a[2], float(a[3]), float(a[4]))
        return 0
    args = p.parse_args(argv)
    pick = {"auto": [None], "off": [False], "on": [True], "both": [False, True]}
    with tempfile.TemporaryDirectory(prefix="flexstate-multicam-") as t:
        tmp = Path(t)
        data = tmp / "data"
        subprocess.run([sys.executable, "-m", "flexstate_service.cli", "simulate", "dynamic", "-n", "2",
                        "-o", str(data), "--seed", "11"], check=True, stdout=subprocess.DEVNULL)
        runs = []
        if args.profile is not None:
            args.profile.mkdir(parents=True, exist_ok=True)
        for rep in range(args.repeat):
            for stride in (int(x) for x in args.strides.split(",")):
                for n in (int(x) for x in args.cams.split(",")):
                    for busy in pick[args.busy_poll]:
                        settings = [(t, False) for t in pick[args.threads]] if args.processes != "on" else []
                        if args.processes != "off" and n > 1:
                            settings.append((None, True))
                        for (threads, procs), links in ((x, lk) for x in settings
                                                        for lk in {"one": ["one"], "cam": ["cam"],
                                                                   "both": ["one", "cam"]}[args.links]):
                            if threads and n == 1:
                                continue   # one camera: one pipeline thread either way
                            for code in ([args.baseline, None] if args.baseline is not None else [None]):
                                row = run_one(tmp, data, n, stride, args.seconds, busy, threads, args.sender,
                                              tuple(args.daemon_args.split()), args.daemon_nice, args.profile,
                                              args.flood, f"-r{rep}" if args.repeat > 1 else "", procs, links,
                                              code)
                                row["repeat"] = rep
                                runs.append(row)
        memory = idle_rss(tmp, [int(x) for x in args.idle_rss.split(",")]) if args.idle_rss else []
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                       "processor": platform.processor()},
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "runs": runs, "memory": memory}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
