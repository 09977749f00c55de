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

import os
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
from flexstate_clients.wire import Keys  # noqa: E402
from flexstate_clients.zenoh_args import free_port  # noqa: E402
from synth import ellipse_sequence  # noqa: E402

__all__ = ["free_port", "client_conf", "DaemonProc", "start_daemon", "send_sequence", "Collector",
           "ACTIONS", "SHAPE", "TINY_CONFIG", "ellipse_sequence", "train_tiny_model"]

STARTUP_TIMEOUT_S = 30.0


def client_conf(endpoint: str) -> Any:
    """A peer session that connects to ``endpoint`` only (multicast scouting off)."""
    from flexstate_clients.zenoh_args import zenoh_config

    return zenoh_config(None, role="client", connect=[endpoint])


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


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
    """Signal ``proc``, wait up to ``timeout`` s, kill it if it is still there; its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def start_daemon(tmp_path: Path, model_path: Path, *args: str, cam: str = "cam0",
                 prefix: str | None = None, wait: bool = True, endpoint: str | None = None) -> DaemonProc:
    """Start ``flexstate serve`` as a subprocess listening on a free loopback port (or on
    ``endpoint``: a daemon coming back where it was); wait until its status queryable answers."""
    import zenoh

    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    port = endpoint.rsplit(":", 1)[1]
    prefix = prefix or f"fst{uuid.uuid4().hex[:8]}"
    log_path = tmp_path / f"daemon-{port}-{uuid.uuid4().hex[:6]}.log"   # one per start
    cmd = [sys.executable, "-m", "flexstate_service.serve", "--model", str(model_path),
           "--cam", cam, "--prefix", prefix, "--listen", endpoint, *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env)
    d = DaemonProc(proc, endpoint, prefix, cam, Path(model_path), log_path)
    if not wait:
        return d
    t_end = time.monotonic() + STARTUP_TIMEOUT_S
    with zenoh.open(client_conf(endpoint)) as s:
        while time.monotonic() < t_end:
            if proc.poll() is not None:
                raise AssertionError(f"daemon exited with {proc.returncode}:\n{d.log()[-3000:]}")
            replies = [r for r in s.get(d.keys.status, timeout=0.5) if r.ok is not None]
            if replies:
                return d
            time.sleep(0.1)
    d.stop()
    raise AssertionError(f"daemon did not answer status within {STARTUP_TIMEOUT_S} s:\n{d.log()[-3000:]}")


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
