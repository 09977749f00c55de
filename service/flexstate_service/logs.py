"""Structured logs on stderr (``key=value`` or JSON lines) and a rate limiter for rejections.

A flood of bad frames must not become a flood of log lines: ``RateLimitedLog`` writes the
first few of each kind, then at most one line per interval saying how many were suppressed.
A line with a ``cam`` field is limited per camera: one camera's flood does not mute another's.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from typing import Any

__all__ = ["setup_logging", "event", "RateLimitedLog"]

LOGGER = "flexstate.serve"


def _kv(value: Any) -> str:
    s = str(value)
    if s == "" or any(c in s for c in ' ="\n'):
        return json.dumps(s)
    return s


class _KVFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", {})
        t = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z"
        parts = [f"t={t}", f"level={record.levelname.lower()}", f"event={record.getMessage()}"]
        parts += [f"{k}={_kv(v)}" for k, v in fields.items()]
        return " ".join(parts)


class _JSONFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {"t": record.created, "level": record.levelname.lower(), "event": record.getMessage()}
        doc.update(getattr(record, "fields", {}))
        return json.dumps(doc, default=str)


def setup_logging(level: str = "info", fmt: str = "kv") -> logging.Logger:
    log = logging.getLogger(LOGGER)
    log.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JSONFormatter() if fmt == "json" else _KVFormatter())
    log.addHandler(handler)
    log.setLevel(level.upper())
    log.propagate = False
    return log


def event(level: int, name: str, **fields: Any) -> None:
    """Log one structured event: ``event=name k=v ...``."""
    log = logging.getLogger(LOGGER)
    if log.isEnabledFor(level):
        log.log(level, name, extra={"fields": fields})


class RateLimitedLog:
    """Per-kind (and per-camera) limiter: ``burst`` lines at once, then one per ``interval_s``
    with a count."""

    def __init__(self, burst: int = 5, interval_s: float = 1.0) -> None:
        self.burst = burst
        self.interval_s = interval_s
        # (cam, kind) -> [tokens, last_time, suppressed]; cameras are a config's few (<= 64)
        self._state: dict[tuple[Any, str], list[float]] = {}

    def __call__(self, level: int, name: str, kind: str, **fields: Any) -> None:
        """Log ``name`` with ``kind=kind`` among its fields, limited per kind."""
        self.limited(level, name, kind, kind=kind, **fields)

    def limited(self, level: int, name: str, key: str, **fields: Any) -> None:
        """Log ``name`` with ``fields`` as they are, limited per ``key`` and per ``cam`` field;
        the first line after a suppression says how many were left out (``suppressed``)."""
        now = time.monotonic()
        if "cam" in fields and fields["cam"] is None:
            del fields["cam"]        # an Ingest outside a daemon (tests, the recorder) names none
        k = (fields.get("cam"), key)
        st = self._state.get(k)
        if st is None:
            st = self._state[k] = [float(self.burst), now, 0.0]
        if now - st[1] >= self.interval_s:
            st[0], st[1] = float(self.burst), now
        if st[0] >= 1:
            st[0] -= 1
            if st[2]:
                fields["suppressed"] = int(st[2])
                st[2] = 0
            event(level, name, **fields)
        else:
            st[2] += 1
