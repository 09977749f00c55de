"""Helpers for tests through a real ``flexstate router`` process: the router and a daemon
started with ``--zenoh-config`` files (those ``flexstate keys`` writes), waited for through
the router."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon_helpers import stop_process

from flexstate_clients import wire
from flexstate_clients._daemon_proc import DaemonProcess
from flexstate_clients.wire import Keys

__all__ = ["RouterProc", "SecuredDaemon", "start_router", "start_daemon_with", "status_of", "wait_status", "load_json5",
           "flexstate_cli"]

STARTUP_TIMEOUT_S = 40.0


def flexstate_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flexstate_service.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def load_json5(path: Path) -> dict[str, Any]:
    """The configs ``flexstate keys`` writes: one ``//`` comment line, then JSON."""
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    return json.loads(text)


@dataclass
class RouterProc:
    proc: subprocess.Popen
    host: str
    port: int
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        return stop_process(self.proc, sig, timeout)


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def start_router(tmp_path: Path, *args: str, host: str = "127.0.0.1", port: int,
                 env: dict[str, str] | None = None) -> RouterProc:
    """``flexstate router ARGS`` as a subprocess; returns once its port accepts connections."""
    log_path = tmp_path / f"router-{port}-{uuid.uuid4().hex[:6]}.log"
    proc = DaemonProcess(list(args), log_path, env=dict(os.environ, **(env or {})),
                         module="flexstate_service.router").proc
    r = RouterProc(proc, host, port, log_path)
    t_end = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"router exited with {proc.returncode}:\n{r.log()[-3000:]}")
        if _accepts(host, port):
            return r
        time.sleep(0.05)
    r.stop()
    raise AssertionError(f"router did not listen on {host}:{port} within {STARTUP_TIMEOUT_S} s:\n{r.log()}")


@dataclass
class SecuredDaemon:
    proc: subprocess.Popen
    keys: Keys
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        return stop_process(self.proc, sig, timeout)


def status_of(session: Any, keys: Keys, timeout: float = 1.0) -> dict[str, Any] | None:
    for reply in session.get(keys.status, timeout=timeout):
        if reply.ok is not None:
            return wire.check_status(reply.ok.payload.to_bytes())
    return None


def wait_status(session: Any, keys: Keys, timeout: float = STARTUP_TIMEOUT_S, proc: Any = None,
                log: Any = None) -> dict[str, Any]:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"daemon exited with {proc.returncode}:\n{log() if log else ''}")
        st = status_of(session, keys, 0.5)
        if st is not None:
            return st
        time.sleep(0.1)
    raise AssertionError(f"no status answer within {timeout} s:\n{log()[-3000:] if log else ''}")


def start_daemon_with(tmp_path: Path, model_path: Path, zenoh_config: Path, *args: str,
                      prefix: str, cam: str = "cam0") -> SecuredDaemon:
    """``flexstate serve --zenoh-config FILE`` as a subprocess (not waited for: ask its status
    through the router with ``wait_status``)."""
    log_path = tmp_path / f"daemon-{cam}-{uuid.uuid4().hex[:6]}.log"
    proc = DaemonProcess(["--model", str(model_path), "--cam", cam, "--prefix", prefix,
                          "--zenoh-config", str(zenoh_config), *args], log_path)
    return SecuredDaemon(proc.proc, Keys(prefix, cam), log_path)
