"""``flexstate serve`` as a child process: start it with its output in a log file, wait until
its ``status`` queryable answers, stop it (SIGTERM, then SIGKILL). The one copy of this, for
``flexstate demo``, the tests and the benchmarks.

``zenoh`` is imported only when waiting (:meth:`DaemonProcess.wait_ready`, ``wait_ready_with``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flexstate.errors import FlexstateError

from . import wire

__all__ = ["PYTHON", "DaemonProcess", "DaemonStartError", "stop_process"]

# The daemon runs as ``python -P -m ...``: without -P, ``-m`` puts the working directory first
# on sys.path, and a folder there named ``flexstate`` (a checkout, a dataset) shadows the
# package (ImportError: cannot import name '__version__').
PYTHON = (sys.executable, "-P")


class DaemonStartError(FlexstateError):
    """The daemon exited while starting, or did not answer in time (the message has its log)."""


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


class DaemonProcess:
    """``flexstate serve ARGS`` as a child process; stdout and stderr go to ``log_path``.

    ``module`` is what runs (``python -P -m MODULE ARGS``); the daemon by default.
    """

    def __init__(self, args: Sequence[str], log_path: str | os.PathLike[str], *,
                 env: dict[str, str] | None = None, module: str = "flexstate_service.serve") -> None:
        self.args = list(args)
        self.log_path = Path(log_path)
        cmd = [*PYTHON, "-m", module, *self.args]
        env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, n: int = 20) -> str:
        return "\n".join(self.log().splitlines()[-n:])

    def wait_ready(self, session: Any, keys: wire.Keys, timeout: float, where: str = "") -> dict[str, Any]:
        """Its first ``status`` answer through ``session``; DaemonStartError (and the daemon
        stopped) when it exits first or does not answer within ``timeout`` seconds."""
        from ._session import NoAnswerError, query_one

        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise DaemonStartError(f"the daemon exited with code {self.proc.returncode} while "
                                       f"starting:\n{self.log_tail()}")
            try:
                return query_one(session, keys.status, 0.5, wire.SCHEMA_STATUS, where)
            except NoAnswerError:
                if time.monotonic() >= deadline:
                    self.stop()
                    raise DaemonStartError(f"the daemon did not answer within {timeout:g} s:\n"
                                           f"{self.log_tail()}") from None

    def wait_ready_with(self, zenoh_flags: Sequence[str], keys: wire.Keys, timeout: float) -> dict[str, Any]:
        """:meth:`wait_ready` through a session of its own, opened from the standard Zenoh
        flags a client would get (``["-e", "tcp/127.0.0.1:7447"]``, ``["--zenoh-config", F]``)."""
        import argparse

        import zenoh

        from ._session import describe_endpoints
        from .zenoh_args import add_zenoh_arguments, zenoh_config

        parser = argparse.ArgumentParser(add_help=False)
        add_zenoh_arguments(parser)
        flags = parser.parse_args(list(zenoh_flags))
        with zenoh.open(zenoh_config(flags, role="client")) as session:
            return self.wait_ready(session, keys, timeout, describe_endpoints(flags))

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        """``sig`` (SIGTERM: the daemon's clean stop), SIGKILL after ``timeout`` s; the exit code."""
        return stop_process(self.proc, sig, timeout)
