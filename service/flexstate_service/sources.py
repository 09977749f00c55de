"""Frame sources: where frames come from when they do not come over Zenoh.

A ``Source`` (the small interface, after lerobot's ``cameras/camera.py``) reads frames from
somewhere in a thread of its own and offers them to an ``Ingest`` (ingest.py: the checks
and the counters), and the episodes it makes itself to a ``ControlInbox``: ``start()``,
``join(timeout)``, ``status`` (what ``status.source`` reports) and ``finished`` (set once it
has run out). An implementation writes ``run()``: read until ``stop`` is set or the source
is exhausted, reporting each failure through ``_failed`` (logged, retried with exponential
back-off, never fatal).

- ``FileSource``: a video file or frame folder, at its own rate, a multiple of it, or as fast
  as the pipeline takes frames (``pace="max"``: waits for ring space instead of dropping).
- ``CameraSource``: an OpenCV camera (index or URL).

Zenoh frames need no Source: the pipeline thread pulls them from the subscriber's channel
(daemon.py).
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexstate_service.ingest import ControlInbox, Ingest
from flexstate_service.logs import RateLimitedLog, event

__all__ = ["Source", "SourceStatus", "RetryDelay", "FileSource", "CameraSource", "to_grey"]

_rl = RateLimitedLog()


class RetryDelay:
    """A reconnect's exponential delay: initial, 2x initial, ... capped at maximum; reset on
    success (named apart from ``flexstate.methods.flex.backoff``, the read-out's back-off to the paper's HMM)."""

    def __init__(self, initial_s: float, maximum_s: float) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self.delay_s = initial_s

    def next(self) -> float:
        d = self.delay_s
        self.delay_s = min(self.delay_s * 2, self.maximum_s)
        return d

    def reset(self) -> None:
        self.delay_s = self.initial_s


@dataclass
class SourceStatus:
    """What ``status`` reports about the source."""

    spec: str
    state: str = "starting"       # starting | running | retrying | done | stopped
    frames: int = 0
    retries: int = 0
    last_error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"spec": self.spec, "state": self.state, "frames": self.frames,
                "retries": self.retries, "last_error": self.last_error}


def to_grey(img: np.ndarray) -> np.ndarray:
    """BGR/BGRA/grey camera output -> grey uint8 (H, W); other types pass through to be rejected."""
    import cv2

    if img.ndim == 3 and img.shape[2] in (3, 4):
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    return img


class Source(abc.ABC):
    """A source running in a daemon thread until ``stop`` is set or it runs out.

    The daemon uses ``start``, ``join``, ``status`` and ``finished``; a new source writes
    ``run`` (and names itself in ``config.parse_source`` and ``Daemon._start_source``)."""

    def __init__(self, spec: str, ingest: Ingest, inbox: ControlInbox, stop: threading.Event, *,
                 retry_initial_s: float = 0.5, retry_max_s: float = 10.0) -> None:
        self.ingest = ingest
        self.inbox = inbox
        self.stop = stop
        self.status = SourceStatus(spec)
        self.retry = RetryDelay(retry_initial_s, retry_max_s)
        self.finished = threading.Event()
        self._thread = threading.Thread(target=self._main, name=f"source:{spec}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def _main(self) -> None:
        try:
            self.run()
        finally:
            if self.status.state != "done":
                self.status.state = "stopped"
            self.finished.set()

    @abc.abstractmethod
    def run(self) -> None:
        """Offer frames to ``self.ingest`` until ``self.stop`` is set or the source runs
        out; a failure goes to ``_failed`` (back-off) and the reading goes on."""

    def _failed(self, error: str) -> None:
        """Report a failure and wait out the back-off (returns early on stop)."""
        self.status.state = "retrying"
        self.status.retries += 1
        self.status.last_error = error
        delay = self.retry.next()
        _rl(logging.WARNING, "source_failed", "source", source=self.status.spec, error=error,
            retry_in_s=round(delay, 3), retries=self.status.retries)
        self.stop.wait(delay)


class FileSource(Source):
    """Frames of a video file or frame folder, ``loop`` passes (0 = forever).

    Frame numbers (seq) count the file's frames: pass p, frame i -> p * n_frames + i, so
    they keep increasing over passes. With ``episode_per_pass`` each pass is one episode
    (id ``<name>#<pass>``), started before its first frame and ended after its last.
    """

    def __init__(self, path: str | Path, ingest: Ingest, inbox: ControlInbox, stop: threading.Event, *,
                 pace: str | float = "native", fps: float | None = None, loop: int = 1,
                 episode_per_pass: bool = False, **kw: Any) -> None:
        super().__init__(f"file:{path}", ingest, inbox, stop, **kw)
        self.path = Path(path)
        self.pace = pace
        self.fps = fps
        self.loop = loop
        self.episode_per_pass = episode_per_pass

    def _rate(self) -> float | None:
        """Frames per second to emit at, None for as fast as possible."""
        if self.pace == "max":
            return None
        from flexstate.io.data import source_fps

        native = self.fps or source_fps(self.path)
        if native is None:
            raise ValueError(f"{self.path}: no frame rate of its own; give fps or pace='max'")
        return native * (1.0 if self.pace == "native" else float(self.pace))

    def run(self) -> None:
        from flexstate.errors import DatasetError
        from flexstate.io.data import iter_frames

        n_per_pass: int | None = None
        p = 0
        while not self.stop.is_set() and (self.loop == 0 or p < self.loop):
            try:
                rate = self._rate()
                frames = iter_frames(self.path)
                first = next(frames)
            except (DatasetError, ValueError, OSError, StopIteration) as exc:
                self._failed(str(exc) or type(exc).__name__)
                continue
            self.status.state = "running"
            self.retry.reset()
            base = p * (n_per_pass or 0)
            episode = f"{self.path.stem}#{p}"
            if self.episode_per_pass:
                self.inbox.offer("start", episode, origin="source")
            i = 0
            t0 = time.perf_counter()
            wait = self.stop if rate is None else None
            try:
                frame: np.ndarray | None = first
                while frame is not None and not self.stop.is_set():
                    if rate is not None:
                        due = t0 + i / rate
                        delay = due - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                    self.ingest.offer_frame(frame, base + i, time.time_ns(), wait)
                    self.status.frames += 1
                    i += 1
                    frame = next(frames, None)
            except (DatasetError, OSError) as exc:
                # A frame that cannot be decoded mid-file ends this pass; the next pass retries.
                event(logging.WARNING, "source_read_error", source=self.status.spec, frame=base + i, error=str(exc))
            if self.episode_per_pass:
                self.inbox.offer("end", episode, origin="source")
            n_per_pass = max(n_per_pass or 0, i)
            p += 1
        if not self.stop.is_set():
            self.status.state = "done"
            event(logging.INFO, "source_done", source=self.status.spec, passes=p, frames=self.status.frames)


class CameraSource(Source):
    """An OpenCV camera (``cv2.VideoCapture(index_or_url)``), reopened with back-off when it
    fails to open or stops delivering frames. ``capture_factory`` stands in for
    ``cv2.VideoCapture`` (tests feed it from a video file: a camera is hardware).
    Frame numbers (seq) count the frames delivered since the daemon started."""

    def __init__(self, target: int | str, ingest: Ingest, inbox: ControlInbox, stop: threading.Event, *,
                 episode_per_stream: bool = False, capture_factory: Callable[[Any], Any] | None = None,
                 max_read_failures: int = 5, **kw: Any) -> None:
        super().__init__(f"camera:{target}", ingest, inbox, stop, **kw)
        self.target = target
        self.episode_per_stream = episode_per_stream
        self.capture_factory = capture_factory
        self.max_read_failures = max_read_failures

    def _open(self) -> Any:
        factory = self.capture_factory
        if factory is None:
            import cv2

            factory = cv2.VideoCapture
        return factory(self.target)

    def run(self) -> None:
        seq = 0
        started = False
        while not self.stop.is_set():
            cap = self._open()
            try:
                if not cap.isOpened():
                    self._failed(f"cannot open camera {self.target!r}")
                    continue
                self.status.state = "running"
                if self.episode_per_stream and not started:
                    self.inbox.offer("start", f"camera-{self.target}", origin="source")
                    started = True
                failures = 0
                while not self.stop.is_set():
                    ok, img = cap.read()
                    if not ok or img is None:
                        failures += 1
                        if failures >= self.max_read_failures:
                            break
                        continue
                    failures = 0
                    self.retry.reset()
                    self.ingest.offer_frame(to_grey(np.asarray(img)), seq, time.time_ns())
                    self.status.frames += 1
                    seq += 1
            finally:
                cap.release()
            if not self.stop.is_set():
                self._failed(f"camera {self.target!r} stopped delivering frames")
        # The stream episode, if any, is closed by the pipeline at shutdown.
