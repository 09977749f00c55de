"""``flexstate demo``: the whole system on one machine, in one command.

1. picks the model (``--model``, else the shipped default ``flexstate.io.zoo.default_model_path()``);
2. simulates a few fresh sequences (``flexstate simulate dynamic``), unless ``--data`` names a
   dataset;
3. starts ``flexstate serve`` as a subprocess on the embedded loopback endpoint
   (``tcp/127.0.0.1:7447``; a free port if that one is taken), waits until it answers;
4. replays the sequences to it at 1000 frames/s (``--rate``/``--speed``), printing a few
   belief lines a second (per-action posteriors as bars) and each decision as it comes;
5. prints a summary table (decision against label for every sequence, accuracy, rate,
   latency), stops the daemon (or keeps it serving with ``--keep-running``) and exits 0.

While it runs, ``flexstate sub`` in another terminal shows the beliefs live.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from flexstate.errors import FlexstateError

from . import wire
from ._daemon_proc import PYTHON, DaemonProcess
from ._session import NoAnswerError, decode, query_one
from ._view import Style, format_belief, format_decision, format_table
from .zenoh_args import DEFAULT_ENDPOINT, free_port, port_is_free

__all__ = ["HELP", "add_arguments", "run", "DaemonProcess", "pick_endpoint", "summary_table"]

HELP = "start the daemon, replay freshly simulated sequences to it and show the decisions"

STARTUP_TIMEOUT_S = 60.0   # loading a model and opening the session; generous for slow disks
STOP_TIMEOUT_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, metavar="FILE",
                        help="model file (default: the shipped 'dynamic' model)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="replay this dataset instead of simulating one")
    parser.add_argument("--sequences", "-n", type=int, default=4, metavar="N",
                        help="sequences to simulate (default: 4)")
    parser.add_argument("--seed", type=int, default=None,
                        help="simulation seed (default: a fresh one each run)")
    parser.add_argument("--frames", type=int, default=None, metavar="T",
                        help="frames per simulated sequence (default: the simulator's)")
    parser.add_argument("--keep-data", default=None, metavar="DIR",
                        help="write the simulated dataset here and keep it (default: a temporary folder)")
    parser.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                        help="frames a second (default: 1000, the simulated camera's rate)")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="multiply the rate by X, e.g. 0.05 to watch in slow motion")
    parser.add_argument("--endpoint", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                        help=f"where the daemon listens (default: {DEFAULT_ENDPOINT}; "
                             "a free port instead if it is taken)")
    parser.add_argument("--prefix", default=wire.DEFAULT_PREFIX, help="key prefix")
    parser.add_argument("--cam", default=wire.DEFAULT_CAM, help="camera id")
    parser.add_argument("--report", default=None, metavar="FILE",
                        help="write the replay report as JSON to FILE")
    parser.add_argument("--belief-rate", type=float, default=10.0, metavar="HZ",
                        help="belief lines a second while replaying (default: 10; 0 = none)")
    parser.add_argument("--keep-running", action="store_true",
                        help="leave the daemon serving after the replay, until Ctrl-C")


def pick_endpoint(endpoint: str) -> tuple[str, bool]:
    """``endpoint`` if its TCP port can be bound, else the same host on a free port.

    Returns (endpoint, moved). Only ``tcp/HOST:PORT`` endpoints are checked."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return endpoint, False
    if port_is_free(host, int(port)):
        return endpoint, False
    return f"tcp/{host}:{free_port(host)}", True


def _model_path(arg: str | None) -> Path:
    if arg is not None:
        path = Path(arg)
        if not path.is_file():
            raise FlexstateError(f"--model {path}: no such file")
        return path
    from flexstate.io.zoo import default_model_path

    return default_model_path("dynamic")


def _simulate(n: int, out: Path, seed: int, frames: int | None = None) -> None:
    """``flexstate simulate dynamic`` in a child process (the simulator's own CLI contract),
    as balanced between the outcomes as ``n`` allows; its progress bar shows on stderr."""
    from flexstate.sim.dynamic import ACTIONS

    if n < 1:
        raise FlexstateError(f"--sequences={n}: must be at least 1")
    counts = {a: n // len(ACTIONS) + (i < n % len(ACTIONS)) for i, a in enumerate(ACTIONS)}
    per_class = ",".join(f"{a}={k}" for a, k in counts.items() if k)
    cmd = [*PYTHON, "-m", "flexstate_service.cli", "simulate", "dynamic",
           "--per-class", per_class, "-o", str(out), "--seed", str(seed)]
    if frames is not None:
        cmd += ["--frames", str(frames)]
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL)
    if proc.returncode != 0:
        raise FlexstateError(f"simulating {n} sequences failed (exit {proc.returncode}, see "
                             "above); pass --data DIR to replay an existing dataset")


def _nothing_processed(status: dict[str, Any], model: Path) -> str:
    """Why a demo scored nothing, in the daemon's words (its rejection reasons)."""
    reasons = status.get("counters", {}).get("bad_reasons") or {}
    shape = status.get("config", {}).get("frame_shape")
    text = "the daemon scored none of the frames"
    if reasons:
        text += " (rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) + ")"
    if shape:
        text += f"; {model.name} takes {shape[0]}x{shape[1]} frames"
    return text + "; use a model trained on data like this (--model) or other data (--data)"


def summary_table(report: dict[str, Any]) -> str:
    """Every sequence's decision against its label, then accuracy, rate and latency."""
    def verdict(action: str | None, label: str | None) -> str:
        return "-" if action is None or label is None else ("yes" if action == label else "NO")

    rows = []
    for s in report["sequences"]:
        # One "right" for each decision: an early failure and a final success are not one answer.
        early = s["decision"] if s["decision_kind"] == "early" else None
        rows.append([s["name"], s["label"], early or "-", s["decision_frame"] if early else None,
                     s["frames"], verdict(early, s["label"]), s["final_decision"],
                     verdict(s["final_decision"], s["label"])])
    lines = [format_table(["sequence", "label", "early decision", "at frame", "of", "right",
                           "final", "right"], rows), ""]
    labelled = [s for s in report["sequences"] if s["label"] is not None]
    if labelled:
        right = sum(1 for s in labelled if s["correct"])
        lines.append(f"accuracy: {right}/{len(labelled)} first decisions right "
                     f"({report['accuracy']:.0%}), final decisions {report['final_accuracy']:.0%}")
    lat, rate = report["latency_ms"], report["rate"]
    if lat["n"]:
        lines.append(f"{report['sent']} frames at {rate['achieved_hz']:.0f} Hz, "
                     f"{report['beliefs_received']} beliefs, capture->belief "
                     f"p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms")
    lines.append(f"every frame accounted for: {'yes' if report['accounted'] else 'NO'} "
                 f"(processed {report['processed']}, decimated {report['decimated']}, "
                 f"dropped {report['dropped']}, rejected {report['rejected']})")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from flexstate.io.data import read_frames  # OpenCV: only when the demo runs

    from .replay import ReplayOptions, find_sequences, replay
    from .zenoh_args import zenoh_config

    keys = wire.Keys(args.prefix, args.cam)
    model = _model_path(args.model)
    out = sys.stdout
    style = Style.for_stream(out)

    printing = threading.Lock()  # belief lines come from Zenoh's thread, the rest from here

    def say(text: str) -> None:
        with printing:
            print(text, file=out, flush=True)

    last_belief = [0.0]

    def on_belief(sample: Any) -> None:
        # Throttle before decoding: at 1 kHz most beliefs are not shown.
        now = time.monotonic()
        if now - last_belief[0] < 1.0 / args.belief_rate:
            return
        try:
            msg = decode(sample.payload.to_bytes(), wire.SCHEMA_BELIEF)
        except wire.WireError:
            return  # the replay's report counts undecodable messages
        last_belief[0] = now
        say(format_belief(msg, style))

    with tempfile.TemporaryDirectory(prefix="flexstate-demo-") as tmp:
        tmpdir = Path(tmp)
        if args.data:
            data = Path(args.data)
        else:
            data = Path(args.keep_data) if args.keep_data else tmpdir / "data"
            seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(3), "little")
            say(f"simulating {args.sequences} sequences (seed {seed}) into {data} ...")
            _simulate(args.sequences, data, seed, args.frames)
        sequences = find_sequences(data)
        if not sequences:
            raise FlexstateError(f"{data}: no sequences to replay")

        endpoint, moved = pick_endpoint(args.endpoint)
        if moved:
            say(f"{args.endpoint} is taken (another daemon?); using {endpoint}")
        daemon = DaemonProcess(["--model", str(model), "--listen", endpoint, "--prefix", args.prefix,
                                "--cam", args.cam], tmpdir / "daemon.log")
        try:
            with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as session:
                status = daemon.wait_ready(session, keys, STARTUP_TIMEOUT_S, endpoint)
                say(f"daemon up on {endpoint} (pid {daemon.proc.pid}), model {model.name} "
                    f"({status.get('model_id')}), actions {', '.join(status.get('actions', []))}")
                say(f"replaying {len(sequences)} sequences at {args.rate * args.speed:g} frames/s; "
                    "watch the beliefs with `flexstate sub`"
                    + (f" -e {endpoint}" if endpoint != DEFAULT_ENDPOINT else ""))
                opts = ReplayOptions(rate=args.rate, speed=args.speed, where=endpoint)
                if args.belief_rate > 0:
                    session.declare_subscriber(keys.belief, on_belief)
                try:
                    report = replay(session, keys, sequences, opts, load=read_frames,
                                    on_decision=lambda m: say(format_decision(m, style)),
                                    log=lambda t: say(f"note: {t}"))
                except NoAnswerError as exc:
                    raise FlexstateError(f"{exc}\nthe daemon's log:\n{daemon.log_tail()}") from None
                say("")
                say(summary_table(report))
                if report["sent"] and not report["processed"]:
                    raise FlexstateError(_nothing_processed(
                        query_one(session, keys.status, 3.0, wire.SCHEMA_STATUS, endpoint), model))
                if args.report:
                    Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
                if args.keep_running:
                    say(f"\nthe daemon keeps serving on {endpoint} (pid {daemon.proc.pid}); "
                        "try `flexstate query status`; Ctrl-C stops it")
                    try:
                        while daemon.proc.poll() is None:
                            time.sleep(0.5)
                    except KeyboardInterrupt:
                        pass
        finally:
            code = daemon.stop(timeout=STOP_TIMEOUT_S)
        if code not in (0, None):
            raise FlexstateError(f"the daemon exited with code {code}:\n{daemon.log_tail()}")
    return 0
