"""The status queryable's throttle: an answer built at most every ``interval_s``, at most
``max_hz`` answers a second.

Any role that may read may ask for status, and each answer was built from scratch on a
Zenoh thread that takes the GIL from the pipeline: a query flood took the frame path's tail
with it (docs/performance.md, *Small costs behind choices in the code*). Built from a
snapshot at most every ``interval_s`` and answered at most ``max_hz`` times a second (a token
bucket of one second's worth), a query flood costs the pipeline a bounded share; queries over
the rate get no answer (the asker's get times out), counted in ``refused``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["StatusThrottle"]


class StatusThrottle:
    """``answer()``: the packed status (rebuilt by ``build`` when older than ``interval_s``),
    or None when over ``max_hz``. Thread-safe: Zenoh may run queryables on several threads."""

    def __init__(self, build: Callable[[], bytes], interval_s: float, max_hz: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.build = build
        self.interval_s = interval_s
        self.max_hz = max_hz
        self.clock = clock
        self._lock = threading.Lock()
        self._packed: bytes | None = None
        self._built_at = 0.0
        self._tokens = max_hz
        self._refill_at = clock()
        self.answered = 0
        self.refused = 0
        self.built = 0

    def answer(self) -> bytes | None:
        with self._lock:
            now = self.clock()
            self._tokens = min(self.max_hz, self._tokens + (now - self._refill_at) * self.max_hz)
            self._refill_at = now
            if self._tokens < 1:
                self.refused += 1
                return None
            self._tokens -= 1
            if self._packed is None or now - self._built_at >= self.interval_s:
                self._packed = self.build()
                self._built_at = now
                self.built += 1
            self.answered += 1
            return self._packed
