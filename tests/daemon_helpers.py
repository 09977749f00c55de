"""Helpers for tests with the real daemon (fixtures: tests/conftest.py): a tiny model trained on synthetic
ellipses, the daemon started as a subprocess (``python -m flexstate_service.serve``) on a
free loopback port, and a client session that talks to it.

    def test_x(daemon):                      # zenoh source, control episodes, tiny model
        with daemon.session() as s:
            send_sequence(s, daemon.keys, frames, "ep1", label="widen")
            final = daemon.wait_decision(...)

    def test_y(daemon_factory):              # other flags
        d = daemon_factory("--stride", "1", "--source", f"file:{path}")
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# The tiny models live beside the service unit tests.
sys.path.insert(0, str(Path(__file__).resolve().parent / "service"))

from synthetic import ACTIONS, SHAPE, TINY_CONFIG, train_tiny_model  # noqa: E402

from flexstate_clients import wire  # noqa: E402
from flexstate_clients._daemon_proc import DaemonProcess, DaemonStartError, stop_process  # noqa: E402
from flexstate_clients.wire import Keys  # noqa: E402
from flexstate_clients.zenoh_args import free_port  # noqa: E402
from synth import ellipse_sequence  # noqa: E402

__all__ = ["free_port", "free_endpoint", "client_conf", "peer_config", "wait_until", "interruptible", "DaemonProc", "start_daemon",
           "stop_process", "send_sequence", "Collector", "ACTIONS", "SHAPE", "TINY_CONFIG", "ellipse_sequence",
           "train_tiny_model"]

STARTUP_TIMEOUT_S = 30.0


def replay_feedback(d: Any, root: Path, tmp: Path, *extra: str) -> dict:
    """``flexstate replay ROOT --feedback`` to daemon ``d`` (a real process): every sequence in
    ROOT/<label>/ is replayed and its folder's name told as its outcome; the replay's report."""
    report = tmp / f"report-{time.monotonic_ns()}.json"
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "replay", str(root), "-e", d.endpoint,
                           "--prefix", d.prefix, "--cam", d.cam, "--feedback", "--report", str(report),
                           *extra, "--connect-timeout", "20", "--settle", "10"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr + d.log()[-3000:]
    return json.loads(report.read_text())


def another_setup(frames: np.ndarray) -> np.ndarray:
    """The same motion filmed in another setup: a grey background, less contrast."""
    return (frames.astype(np.float32) * 0.7 + 45).astype(np.uint8)


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port nobody listens on right now."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer_config(listen: str | None = None, connect: str | None = None) -> Any:
    """A peer session's config on explicit endpoints, multicast scouting off (a test's own
    publisher or subscriber, no daemon)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


def wait_until(predicate: Callable[[], Any], timeout: float = 5.0, what: str = "condition") -> None:
    """Poll ``predicate`` every 10 ms; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def interruptible() -> None:
    """``preexec_fn`` for a child a test will Ctrl-C (SIGINT): the signal at its default, so
    Python gives the child its KeyboardInterrupt, whatever this run inherited (a test run
    started in the background of a shell ignores SIGINT, and so would its children)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def client_conf(endpoint: str) -> Any:
    """A peer session that connects to ``endpoint`` only (multicast scouting off), retrying
    every 50-200 ms while the daemon is still starting: Zenoh's default backoff (1, 2, 4 s)
    connected most fixtures at 7 s, where a daemon listens after 2.5-4 s."""
    from flexstate_clients.zenoh_args import zenoh_config

    conf = zenoh_config(None, role="client", connect=[endpoint])
    conf.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}')
    return conf


@dataclass
class DaemonProc:
    proc: subprocess.Popen
    endpoint: str
    prefix: str
    cam: str
    model_path: Path
    log_path: Path
    keys: Keys = field(init=False)

    def __post_init__(self) -> None:
        self.keys = Keys(self.prefix, self.cam)

    @contextmanager
    def session(self) -> Iterator[Any]:
        import zenoh

        with zenoh.open(client_conf(self.endpoint)) as s:
            yield s

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def status(self, session: Any, timeout: float = 3.0) -> dict[str, Any]:
        for reply in session.get(self.keys.status, timeout=timeout):
            if reply.ok is not None:
                return wire.check_status(reply.ok.payload.to_bytes())
        raise AssertionError(f"no status answer from the daemon; log:\n{self.log()[-3000:]}")

    def wait_status(self, session: Any, pred: Callable[[dict[str, Any]], bool], timeout: float = 10.0
                    ) -> dict[str, Any]:
        """Poll status until ``pred(status)``; the last status on timeout (for the assert)."""
        t_end = time.monotonic() + timeout
        st = self.status(session)
        while not pred(st) and time.monotonic() < t_end:
            time.sleep(0.05)
            st = self.status(session)
        return st

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        return stop_process(self.proc, sig, timeout)


def start_daemon(tmp_path: Path, model_path: Path, *args: str, cam: str = "cam0",
                 prefix: str | None = None, wait: bool = True, endpoint: str | None = None) -> DaemonProc:
    """Start ``flexstate serve`` as a subprocess listening on a free loopback port (or on
    ``endpoint``: a daemon coming back where it was); wait until its status queryable answers."""
    import zenoh

    endpoint = endpoint or free_endpoint()
    port = endpoint.rsplit(":", 1)[1]
    prefix = prefix or f"fst{uuid.uuid4().hex[:8]}"
    log_path = tmp_path / f"daemon-{port}-{uuid.uuid4().hex[:6]}.log"   # one per start
    proc = DaemonProcess(["--model", str(model_path), "--cam", cam, "--prefix", prefix, "--listen", endpoint,
                          *args], log_path)
    d = DaemonProc(proc.proc, endpoint, prefix, cam, Path(model_path), log_path)
    if wait:
        with zenoh.open(client_conf(endpoint)) as s:
            try:
                proc.wait_ready(s, d.keys, STARTUP_TIMEOUT_S, endpoint)
            except DaemonStartError as exc:
                raise AssertionError(f"{str(exc).splitlines()[0]}\n{d.log()[-3000:]}") from None
    return d


def send_sequence(session: Any, keys: Keys, frames: np.ndarray, episode: str, *, label: str | None = None,
                  seq0: int = 0, start: bool = True, end: bool = True, publisher: Any = None,
                  period_s: float = 0.0) -> list[int]:
    """Publish ``start``, every frame (raw pixels + metadata, seq0, seq0+1, ...), ``end``.
    Frames go with congestion control BLOCK so the test itself never drops one. Returns the
    seq numbers sent."""
    import zenoh

    pub = publisher or session.declare_publisher(keys.frames, congestion_control=zenoh.CongestionControl.BLOCK)
    ctl = dict(congestion_control=zenoh.CongestionControl.BLOCK)
    if start:
        session.put(keys.episode, wire.episode_msg("start", episode, time.time_ns(), label), **ctl)
    seqs = []
    for i, f in enumerate(frames):
        seq = seq0 + i
        H, W = f.shape
        pub.put(np.ascontiguousarray(f).tobytes(), attachment=wire.frame_meta(seq, time.time_ns(), H, W))
        seqs.append(seq)
        if period_s:
            time.sleep(period_s)
    if end:
        session.put(keys.episode, wire.episode_msg("end", episode, time.time_ns(), label), **ctl)
    if publisher is None:
        pub.undeclare()
    return seqs


class Collector:
    """Collects beliefs and decisions from a subscriber session (callbacks on Zenoh threads)."""

    def __init__(self) -> None:
        self.beliefs: list[dict[str, Any]] = []
        self.decisions: list[dict[str, Any]] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()

    def on_belief(self, sample: Any) -> None:
        try:
            msg = wire.check_belief(sample.payload.to_bytes())
        except wire.WireError as exc:
            self.errors.append(str(exc))
            return
        with self._lock:
            self.beliefs.append(msg)

    def on_decision(self, sample: Any) -> None:
        try:
            msg = wire.check_decision(sample.payload.to_bytes())
        except wire.WireError as exc:
            self.errors.append(str(exc))
            return
        with self._lock:
            self.decisions.append(msg)

    def subscribe(self, session: Any, keys: Keys) -> list[Any]:
        return [session.declare_subscriber(keys.belief, self.on_belief),
                session.declare_subscriber(keys.decision, self.on_decision)]

    def final(self, episode: str) -> dict[str, Any] | None:
        with self._lock:
            return next((d for d in self.decisions if d["episode"] == episode and d["kind"] == "final"), None)

    def wait_final(self, episode: str, timeout: float = 10.0) -> dict[str, Any] | None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            d = self.final(episode)
            if d is not None:
                return d
            time.sleep(0.02)
        return None

    def beliefs_of(self, episode: str) -> list[dict[str, Any]]:
        with self._lock:
            return [b for b in self.beliefs if b["episode"] == episode]


class SenderTap:
    """What a sender (``flexstate replay``, a camera) put on a camera's ``frames`` and
    ``episode`` keys, seen by a subscriber of the test's own: each frame's metadata with the
    CRC of its pixels, and every episode message in order. The daemon's side is in its
    counters; this is the other end of the link."""

    def __init__(self, session: Any, keys: Keys) -> None:
        import zlib

        import zenoh

        self.frames: list[dict[str, Any]] = []
        self.control: list[dict[str, Any]] = []
        self._lock = threading.Lock()

        def on_frame(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            meta = wire.check_frame_meta(att, len(payload))
            with self._lock:
                self.frames.append({**meta, "crc": zlib.crc32(payload)})

        def on_episode(sample: Any) -> None:
            with self._lock:
                self.control.append(wire.check_episode_msg(sample.payload.to_bytes()))

        # Direct callbacks: one Zenoh thread per key, so the order within a key is kept.
        self.subs = [session.declare_subscriber(keys.frames, zenoh.handlers.Callback(on_frame, indirect=False)),
                     session.declare_subscriber(keys.episode, zenoh.handlers.Callback(on_episode, indirect=False))]

    def wait_frames(self, n: int, timeout: float = 10.0) -> list[dict[str, Any]]:
        wait_until(lambda: len(self.frames) >= n, timeout, f"{n} frames at the tap")
        with self._lock:
            return list(self.frames)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
