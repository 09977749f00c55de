"""What mutual TLS through the router costs, beside plain TCP through the same router.

    python bench/tls.py [--pings N] [--rounds R] [--daemon-seconds S] [--out bench/results/<today>/tls.json]

Two measurements, each alternating TCP and TLS rounds (ABAB...) so both see the same machine:

1. **ping-pong**: a 256x256 frame (64 KiB, as a camera sends) from one client session to
   another through a real ``flexstate router`` process, answered by a small message (a
   belief's size, 300 B), one exchange per millisecond (1 kHz): the round trip's p50/p99
   and the router's CPU. TLS runs with the configs ``flexstate keys`` writes (camera-side
   rights for the sender, daemon-side for the echo, the access rules on); TCP with a router
   on ``-l tcp/...`` and no rules.
2. **the daemon end to end** (``--daemon-seconds``, 0 skips): ``flexstate serve`` (the
   shipped model, every frame, ``--busy-poll``) fed by ``flexstate replay`` at 1000 Hz, both
   in client mode through the router: capture -> belief p50/p99 from the replay's report.

Writes JSON with the machine (CPU, cores, versions, load average) and every round.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from procstat import cpu_s

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

def machine() -> dict[str, Any]:
    from importlib.metadata import version

    import zenoh  # noqa: F401

    info: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform(),
                            "eclipse-zenoh": version("eclipse-zenoh"), "cryptography": version("cryptography"),
                            "load_average_start": list(os.getloadavg())}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        info["cpu"] = fields.get("Model name", "?").strip()
        info["cores"] = int(fields.get("CPU(s)", "0").strip() or 0)
        info["aes_ni"] = " aes " in f" {fields.get('Flags', '')} "
    except (OSError, subprocess.CalledProcessError):
        info["cpu"], info["cores"] = platform.processor() or "?", os.cpu_count()
    return info


def wait_port(proc: subprocess.Popen, port: int, log: Path, timeout: float = 60.0) -> None:
    import socket

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"the router exited: {log.read_text(errors='replace')}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"the router did not listen on {port} within {timeout} s")


def stop(proc: subprocess.Popen) -> None:
    from flexstate_clients._daemon_proc import stop_process

    stop_process(proc, timeout=15)


# -- 1. ping-pong -------------------------------------------------------------------------------
def echo_main(conf_path: str, endpoint: str | None, prefix: str) -> None:
    """The echo side (a subprocess): frames in, a belief-sized answer out."""
    import threading

    import zenoh

    from flexstate_clients.wire import Keys
    from flexstate_clients.zenoh_args import zenoh_config

    keys = Keys(prefix, "cam0")
    conf = (zenoh.Config.from_file(conf_path) if conf_path
            else zenoh_config(None, mode="client", connect=[endpoint]))
    set_shm(conf)
    answer = bytes(300)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with zenoh.open(conf) as s:
        pub = s.declare_publisher(keys.belief, congestion_control=zenoh.CongestionControl.DROP)
        s.declare_subscriber(keys.frames, lambda sample: pub.put(answer, attachment=sample.attachment))
        print("ready", flush=True)
        while not done.wait(0.2):
            pass


def shm_on() -> bool:
    return os.environ.get("FLEXSTATE_BENCH_SHM", "1") != "0"


def shm_args() -> list[str]:
    """Every process gets the same shared-memory setting (``flexstate keys`` writes it off,
    Zenoh's own default is on): on one host Zenoh moves payloads of 3 KiB and more through
    shared memory, not through the link, and TLS then encrypts little of a frame."""
    return ["--cfg", f"transport/shared_memory/enabled:{'true' if shm_on() else 'false'}"]


def set_shm(conf) -> None:
    conf.insert_json5("transport/shared_memory/enabled", "true" if shm_on() else "false")


def ping_round(conf, prefix: str, n: int, router_pid: int) -> dict[str, Any]:
    import threading

    import zenoh

    from flexstate_clients.wire import Keys

    keys = Keys(prefix, "cam0")
    frame = np.random.default_rng(0).integers(0, 255, 256 * 256, dtype=np.uint8).tobytes()
    rtt = np.full(n, np.nan)
    got = threading.Event()
    current = [-1]

    def on_answer(sample) -> None:
        i = int.from_bytes(sample.attachment.to_bytes(), "little")
        if i == current[0]:
            rtt[i] = time.perf_counter() - sent[0]
            got.set()

    sent = [0.0]
    with zenoh.open(conf) as s:
        s.declare_subscriber(keys.belief, on_answer)
        pub = s.declare_publisher(keys.frames)
        t_end = time.monotonic() + 30
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.01)
        time.sleep(0.5)
        # warm-up
        for i in range(50):
            pub.put(frame, attachment=(10**6 + i).to_bytes(8, "little"))
            time.sleep(0.001)
        cpu0 = cpu_s(router_pid)
        t0 = time.perf_counter()
        next_t = t0
        lost = 0
        for i in range(n):
            got.clear()
            current[0] = i
            now = time.perf_counter()
            if next_t > now:
                time.sleep(next_t - now)
            sent[0] = time.perf_counter()
            pub.put(frame, attachment=i.to_bytes(8, "little"))
            if not got.wait(0.5):
                lost += 1
            next_t += 0.001
        wall = time.perf_counter() - t0
        cpu = cpu_s(router_pid) - cpu0
    ms = rtt[~np.isnan(rtt)] * 1e3
    return {"n": n, "answered": int(ms.size), "lost": lost, "rtt_ms_p50": float(np.median(ms)),
            "rtt_ms_p99": float(np.percentile(ms, 99)), "rtt_ms_mean": float(ms.mean()),
            "rtt_ms_max": float(ms.max()), "rate_hz": n / wall, "router_cpu_cores": cpu / wall}


# -- 2. the daemon end to end -------------------------------------------------------------------
def daemon_round(kind: str, zargs: list[str], zargs_replay: list[str], data: Path, seconds: int,
                 router_pid: int, tmp: Path) -> dict[str, Any]:
    from flexstate_clients._daemon_proc import DaemonProcess
    from flexstate_clients.wire import Keys

    # The access rules name one prefix; a camera id of its own per round keeps rounds apart.
    prefix, cam = "benchp", f"c{uuid.uuid4().hex[:6]}"
    daemon = DaemonProcess(["--prefix", prefix, "--cam", cam, "--stride", "1", "--busy-poll", *zargs],
                           tmp / f"daemon-{kind}-{cam}.log")
    report = tmp / f"report-{kind}-{cam}.json"
    try:
        daemon.wait_ready_with(zargs_replay, Keys(prefix, cam), 60.0)
        cpu0, rcpu0, t0 = cpu_s(daemon.pid), cpu_s(router_pid), time.perf_counter()
        replay = subprocess.run(
            [sys.executable, "-m", "flexstate_service.cli", "replay", str(data), "--prefix", prefix,
             "--cam", cam, "--rate", "1000", "--loop", str(seconds), "--report", str(report),
             "--quiet", "--connect-timeout", "60", "--settle", "3", *zargs_replay],
            stdout=open(tmp / f"replay-{kind}-{cam}.log", "w"), stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t0
        cpu, rcpu = cpu_s(daemon.pid) - cpu0, cpu_s(router_pid) - rcpu0
    finally:
        daemon.stop(timeout=15)
    if replay.returncode != 0 or not report.exists():
        tail = (tmp / f"replay-{kind}-{cam}.log").read_text(errors="replace")[-1500:]
        raise RuntimeError(f"replay failed ({replay.returncode}): {tail}")
    r = json.loads(report.read_text())
    send_s = (r.get("rate") or {}).get("send_s") or wall
    return {"sent": r["sent"], "processed": r["processed"], "dropped": r["dropped"],
            "rejected": r["rejected"], "lost_in_transit": r.get("lost_in_transit"),
            "beliefs_received": r["beliefs_received"], "latency_ms": r["latency_ms"],
            "daemon_latency_ms": r.get("daemon_latency_ms"), "send_s": send_s,
            "daemon_cpu_cores": cpu / send_s, "router_cpu_cores": rcpu / send_s}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pings", type=int, default=3000, help="exchanges per ping-pong round (default 3000)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of each kind (default 3)")
    p.add_argument("--daemon-seconds", type=int, default=20, help="per daemon round (default 20; 0 skips)")
    p.add_argument("--daemon-rounds", type=int, default=2)
    p.add_argument("--shm", choices=["on", "off"], default="on",
                   help="Zenoh's shared memory for large payloads on one host, in every process "
                        "(default on, Zenoh's default); off: every byte goes through the link, as "
                        "from another host (and as the configs of flexstate keys have it)")
    p.add_argument("--out", type=Path,
                   default=REPO / "bench" / "results" / time.strftime("%Y-%m-%d", time.gmtime()) / "tls.json")
    p.add_argument("--echo", nargs=3, metavar=("CONF", "ENDPOINT", "PREFIX"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.echo:
        echo_main(args.echo[0] if args.echo[0] != "-" else "", args.echo[1], args.echo[2])
        return

    import zenoh

    from flexstate_clients.zenoh_args import free_port, zenoh_config
    from flexstate_service.security import write_deployment

    info = machine()
    os.environ["FLEXSTATE_BENCH_SHM"] = "0" if args.shm == "off" else "1"   # the echo subprocesses read it too
    shm = shm_args()
    out: dict[str, Any] = {"machine": info, "shared_memory": args.shm, "ping_pong": [], "daemon": []}
    with tempfile.TemporaryDirectory(prefix="flexstate-bench-tls-") as tmpd:
        tmp = Path(tmpd)
        tls_port, tcp_port = free_port(), free_port()
        keys = tmp / "keys"
        write_deployment(keys, f"tls/127.0.0.1:{tls_port}", prefix="benchp")
        routers = {
            "tls": subprocess.Popen([sys.executable, "-m", "flexstate_service.router", "-c",
                                     str(keys / "router.json5"), *shm],
                                    stdout=open(tmp / "router-tls.log", "wb"), stderr=subprocess.STDOUT),
            "tcp": subprocess.Popen([sys.executable, "-m", "flexstate_service.router", *shm,
                                     "-l", f"tcp/127.0.0.1:{tcp_port}"],
                                    stdout=open(tmp / "router-tcp.log", "wb"), stderr=subprocess.STDOUT),
        }
        tcp_ep = f"tcp/127.0.0.1:{tcp_port}"
        try:
            for kind, port in (("tls", tls_port), ("tcp", tcp_port)):
                wait_port(routers[kind], port, tmp / f"router-{kind}.log")
            confs = {"tls": (str(keys / "daemon.json5"), "-", str(keys / "replay.json5")),
                     "tcp": ("-", tcp_ep, None)}
            for rnd in range(args.rounds):
                for kind in ("tcp", "tls"):
                    echo_conf, echo_ep, client_conf = confs[kind]
                    echo = subprocess.Popen([sys.executable, __file__, "--echo", echo_conf, echo_ep, "benchp"],
                                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                    try:
                        line = echo.stdout.readline()
                        if "ready" not in line:
                            raise RuntimeError(f"echo did not start: {line}{echo.stdout.read()}")
                        conf = (zenoh.Config.from_file(client_conf) if client_conf
                                else zenoh_config(None, mode="client", connect=[tcp_ep]))
                        set_shm(conf)
                        row = ping_round(conf, "benchp", args.pings, routers[kind].pid)
                    finally:
                        stop(echo)
                    row.update(kind=kind, round=rnd)
                    out["ping_pong"].append(row)
                    print(f"ping-pong {kind} round {rnd}: p50 {row['rtt_ms_p50']:.3f} ms, p99 "
                          f"{row['rtt_ms_p99']:.3f} ms, router {row['router_cpu_cores']:.3f} cores, "
                          f"lost {row['lost']}", flush=True)
            if args.daemon_seconds:
                from frames import write_dataset

                data = write_dataset(tmp / "data", 1, 500, 256, seed=900)
                # The daemon and the replay in client mode through the router, as deployed.
                for rnd in range(args.daemon_rounds):
                    for kind in ("tcp", "tls"):
                        row = _daemon_kind(kind, tmp, data, args.daemon_seconds, tcp_ep, routers)
                        row.update(kind=kind, round=rnd)
                        out["daemon"].append(row)
                        lat = row["latency_ms"]
                        print(f"daemon {kind} round {rnd}: {row['processed']}/{row['sent']} processed, "
                              f"p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, daemon "
                              f"{row['daemon_cpu_cores']:.2f} cores, router {row['router_cpu_cores']:.2f}",
                              flush=True)
        finally:
            for r in routers.values():
                stop(r)
    info["load_average_end"] = list(os.getloadavg())
    out["summary"] = _summary(out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["summary"], indent=2))
    print(f"wrote {args.out}")


def _daemon_kind(kind: str, tmp: Path, data: Path, seconds: int, tcp_ep: str, routers) -> dict[str, Any]:
    shm = shm_args()
    if kind == "tcp":
        z = ["--mode", "client", "-e", tcp_ep, *shm]
        return daemon_round(kind, z, z, data, seconds, routers["tcp"].pid, tmp)
    keys = tmp / "keys"
    return daemon_round(kind, ["--zenoh-config", str(keys / "daemon.json5"), *shm],
                        ["--zenoh-config", str(keys / "replay.json5"), *shm], data, seconds,
                        routers["tls"].pid, tmp)


def _summary(out: dict[str, Any]) -> dict[str, Any]:
    s: dict[str, Any] = {}
    for kind in ("tcp", "tls"):
        rows = [r for r in out["ping_pong"] if r["kind"] == kind]
        if rows:
            s[f"ping_pong_{kind}"] = {k: float(np.median([r[k] for r in rows]))
                                      for k in ("rtt_ms_p50", "rtt_ms_p99", "router_cpu_cores")}
        rows = [r for r in out["daemon"] if r["kind"] == kind]
        if rows:
            s[f"daemon_{kind}"] = {"p50_ms": [r["latency_ms"]["p50"] for r in rows],
                                   "p99_ms": [r["latency_ms"]["p99"] for r in rows],
                                   "processed_of_sent": [f"{r['processed']}/{r['sent']}" for r in rows],
                                   "router_cpu_cores": [round(r["router_cpu_cores"], 3) for r in rows]}
    return s


if __name__ == "__main__":
    main()
