"""Frame sources and the producer side of the FrameRing.

- ``Ingest``: validates every frame where it enters (shape, dtype, wire metadata), counts it
  (received, bad by reason) and pushes it into the ring. Frames of another shape or type than
  the daemon's are rejected, never resized: a silent resize would feed the model a picture it
  was not trained on.
- ``ControlInbox``: episode start/end messages, validated, stamped with the ring position at
  which they arrived, so the pipeline applies them in order with the frames around them.
- ``FileSource`` (video file or frame folder, at its own rate, a multiple of it, or as fast
  as the pipeline takes frames), ``CameraSource`` (OpenCV index or URL). Each runs in its
  own thread; a failure is logged and retried with exponential back-off, never fatal. Zenoh
  frames need no thread: the pipeline thread pulls them from the subscriber's channel and
  calls ``Ingest.offer_wire`` (daemon.py).

Ring overflow: live sources (camera, Zenoh, a file at a real-time pace) drop the newest
frame when the ring is full (counted in ``dropped``); a file read at ``pace="max"`` waits
for space instead, since nothing is lost by reading a file later.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate_clients.wire import (
    MAX_ATTACHMENT_BYTES,
    WireError,
    check_episode_msg,
    check_frame_meta,
)
from flexstate_service.logs import RateLimitedLog, event
from flexstate_service.ring import FrameRing

__all__ = ["MAX_ATTACHMENT_BYTES", "IngestCounters", "Ingest", "ControlEvent", "ControlInbox", "SourceStatus", "Backoff",
           "FileSource", "CameraSource", "to_grey"]

_rl = RateLimitedLog()

# The pipeline's bound on a sender's clock (Pipeline control_max_wait_s): a frame that
# arrived this long after an episode message comes after it whatever its stamp.
CONTROL_MAX_WAIT_NS = 500_000_000


@dataclass
class IngestCounters:
    """Producer-side counts (written by the one producer thread at a time)."""

    received: int = 0
    seq_gaps: int = 0      # Zenoh frames: seq numbers skipped within an episode (Ingest._count_seq)
    bad: dict[str, int] = field(default_factory=dict)
    control_rejected: int = 0
    control_received: int = 0
    # Not a count: the Ingest that counts ``seq_gaps`` into these counters, told by the
    # ControlInbox sharing them of every episode message it takes in (seq_gaps are per episode).
    seq_runs: Ingest | None = field(default=None, repr=False, compare=False)

    def bad_total(self) -> int:
        return sum(self.bad.values())


class Ingest:
    """The one door into the ring. Thread-safe for several producers (a source thread and
    the pipeline thread pulling Zenoh frames could both offer), through a lock that is
    uncontended when frames come from one source; the ring itself stays lock-free between
    producer and consumer. ``clock`` stamps each frame's arrival: monotonic, since the waits
    measured from it must not stall when the host's wall clock steps back."""

    def __init__(self, ring: FrameRing, counters: IngestCounters,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.ring = ring
        self.counters = counters
        self.shape = ring.shape
        self._frame_bytes = ring.shape[0] * ring.shape[1]   # uint8 pixels
        self.clock = clock
        self._lock = threading.Lock()
        # seq_gaps, per run: the frames since the last episode start (a publisher may restart
        # its numbering at every start). _recent: this run's frames of the last
        # CONTROL_MAX_WAIT_NS (seq, t_capture_ns, arrival, gap counted, seq before).
        self._last_wire_seq: int | None = None
        self._run_episode: str | None = None    # the episode whose start began the run, open
        self._run_t_ns: int | None = None       # its start's stamp
        self._run_arrival = 0
        self._prev_last_seq: int | None = None  # the run before, for its late frames
        self._recent: deque[tuple[int, int, int, int, int | None]] = deque(maxlen=4096)
        counters.seq_runs = self

    def _bad(self, reason: str, **fields: Any) -> bool:
        c = self.counters
        c.bad[reason] = c.bad.get(reason, 0) + 1
        _rl(logging.WARNING, "frame_rejected", reason, **fields)
        return False

    def offer_frame(self, frame: np.ndarray, seq: int, t_capture_ns: int,
                    wait_while_full: threading.Event | None = None) -> bool:
        """A decoded frame from a camera or file. With ``wait_while_full`` (a stop event) the
        call waits for ring space until the event is set, instead of dropping."""
        with self._lock:
            self.counters.received += 1
            if frame.dtype != np.uint8:
                return self._bad("dtype", seq=seq, dtype=str(frame.dtype))
            if frame.shape != self.shape:
                return self._bad("shape", seq=seq, shape=list(frame.shape), expected=list(self.shape))
            if wait_while_full is not None:
                while self.ring.full() and not wait_while_full.is_set():
                    time.sleep(0.0005)
            return self.ring.try_push(frame, seq, t_capture_ns, self.clock())

    def offer_wire(self, payload: Sized, attachment: Sized | None) -> bool:
        """A frame sample from Zenoh: raw pixels + msgpack metadata (wire.check_frame_meta).

        ``payload`` and ``attachment`` are bytes or ``zenoh.ZBytes`` (anything with ``len``
        and ``to_bytes``): sizes are checked first, on the sample as it came, and only what
        can be a frame of this camera is copied and decoded. A payload of another size than
        H*W is no frame of ours, and an attachment over ``MAX_ATTACHMENT_BYTES`` is no frame
        metadata: decoding a 60 MB msgpack attachment first held the GIL for seconds and
        froze the pipeline (issue 12)."""
        t_rx = self.clock()
        with self._lock:
            self.counters.received += 1
            n = len(payload)
            if n == 0:
                return self._bad("empty", bytes=0)
            if n != self._frame_bytes:
                return self._bad("size", bytes=n, expected=self._frame_bytes)
            if attachment is not None and len(attachment) > MAX_ATTACHMENT_BYTES:
                return self._bad("attachment_size", bytes=len(attachment), limit=MAX_ATTACHMENT_BYTES)
            if not isinstance(payload, bytes | bytearray | memoryview):
                payload = payload.to_bytes()  # type: ignore[attr-defined]
            if attachment is not None and not isinstance(attachment, bytes | bytearray | memoryview):
                attachment = attachment.to_bytes()  # type: ignore[attr-defined]
            try:
                meta = check_frame_meta(attachment, n)  # type: ignore[arg-type]
            except WireError as exc:
                return self._bad("wire", error=str(exc))
            seq = meta["seq"]
            if tuple(meta["shape"]) != self.shape:
                return self._bad("shape", seq=seq, shape=meta["shape"], expected=list(self.shape))
            # Counted once the frame passed every check (a rejected frame's seq says nothing),
            # before the push (a frame dropped on a full ring reached us: no hole).
            self._count_seq(seq, meta["t_capture_ns"], t_rx)
            return self.ring.try_push_bytes(payload, seq, meta["t_capture_ns"], t_rx)  # type: ignore[arg-type]

    def _count_seq(self, seq: int, t: int, t_rx: int) -> None:
        """Frames that never got here (lost by the sender, on the way, or in Zenoh's queue
        when the pipeline stalled) show as holes in the sender's numbering, counted per run:
        the frames after one episode start, ordered with it as the pipeline does (by the
        sender's clock, bounded by arrival), since a publisher may restart its numbering at
        every start. Within a run only a seq above the last counts; one that is not (a
        duplicate, out of order, a numbering restarted without a start) is a frame the
        pipeline rejects (``seq``) and moves nothing. A start that arrives after frames
        stamped after it (Zenoh does not order the two keys) takes their holes back: they
        were counted against the run before."""
        if (self._run_t_ns is not None and t < self._run_t_ns
                and t_rx - self._run_arrival < CONTROL_MAX_WAIT_NS):
            prev = self._prev_last_seq          # a late frame of the run before the start
            if prev is None or seq > prev:
                self.counters.seq_gaps += 0 if prev is None else seq - prev - 1
                self._prev_last_seq = seq
            return
        last = self._last_wire_seq
        if last is None or seq > last:
            gap = 0 if last is None else seq - last - 1
            self.counters.seq_gaps += gap
            self._last_wire_seq = seq
            recent = self._recent
            while recent and t_rx - recent[0][2] >= CONTROL_MAX_WAIT_NS:
                recent.popleft()
            recent.append((seq, t, t_rx, gap, last))

    def episode_mark(self, kind: str, episode: str, t_ns: int | None, arrival: int) -> None:
        """An episode message ControlInbox took in (its thread)."""
        with self._lock:
            self._mark(kind, episode, t_ns, arrival)

    def _mark(self, kind: str, episode: str, t_ns: int | None, arrival: int) -> None:
        """A start begins a new run (unless the pipeline will refuse it: the open episode's
        start again, not stamped later)."""
        if kind == "end":
            if episode == self._run_episode:
                self._run_episode = None
            return
        if episode == self._run_episode and (t_ns is None or self._run_t_ns is None or t_ns <= self._run_t_ns):
            return
        # This run's frames that arrived shortly before the start but are stamped after it
        # are the new run's first frames.
        moved, kept = [], []
        for r in self._recent if t_ns is not None else ():
            (moved if r[1] >= t_ns and arrival - r[2] < CONTROL_MAX_WAIT_NS else kept).append(r)
        self.counters.seq_gaps -= sum(r[3] for r in moved)
        self._prev_last_seq = (kept[-1][0] if kept else moved[0][4]) if moved else self._last_wire_seq
        self._recent.clear()
        self._last_wire_seq = None
        self._run_episode, self._run_t_ns, self._run_arrival = episode, t_ns, arrival
        for seq, t, t_rx, _gap, _before in moved:
            last = self._last_wire_seq
            gap = 0 if last is None else seq - last - 1
            self.counters.seq_gaps += gap
            self._last_wire_seq = seq
            self._recent.append((seq, t, t_rx, gap, last))


@dataclass(frozen=True)
class ControlEvent:
    """An episode start/end waiting to be applied between two frames.

    With ``t_ns`` (a control message's send time) it applies before the first frame captured
    at or after ``t_ns``: Zenoh does not keep the order between samples of different keys
    (measured here: an ``end`` put after 40 frames is delivered before some of them), so the
    sender's clock, shared by its frames and its control messages, orders them. Without
    ``t_ns`` (events a source makes itself) it applies before ring index ``position``.
    """

    position: int          # ring write count when the event arrived
    kind: str              # "start" | "end"
    episode: str
    label: str | None = None
    origin: str = "control"  # "control" (a message), "source" (a file pass / camera stream)
    t_ns: int | None = None
    arrival_ns: int = 0      # time.monotonic_ns() on arrival (waits; compared with frames' arrivals)


class ControlInbox:
    """Bounded FIFO of episode events, written by the control callback (or a source), read
    by the pipeline. deque append/popleft are atomic in CPython; the bound is checked here."""

    def __init__(self, ring: FrameRing, counters: IngestCounters, capacity: int = 1024,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.ring = ring
        self.counters = counters
        self.capacity = capacity
        self.clock = clock   # arrival stamps, on the same monotonic clock as Ingest's
        self.events: deque[ControlEvent] = deque()

    def offer_wire(self, payload: bytes) -> bool:
        self.counters.control_received += 1
        try:
            msg = check_episode_msg(payload)
        except WireError as exc:
            return self.reject("invalid", error=str(exc))
        t_ns = msg.get("t_ns")
        t_ns = t_ns if isinstance(t_ns, int) and not isinstance(t_ns, bool) else None
        arrival = self.clock()
        if not self.offer(msg["kind"], msg["episode"], msg.get("label"), t_ns=t_ns, arrival_ns=arrival):
            return False
        runs = self.counters.seq_runs   # Ingest's seq_gaps: the Zenoh frames' runs begin at starts
        if runs is not None:
            runs.episode_mark(msg["kind"], msg["episode"], t_ns, arrival)
        return True

    def offer(self, kind: str, episode: str, label: str | None = None, origin: str = "control",
              t_ns: int | None = None, arrival_ns: int | None = None) -> bool:
        if len(self.events) >= self.capacity:
            return self.reject("inbox_full", episode=episode)
        self.events.append(ControlEvent(self.ring.write_count, kind, episode, label, origin, t_ns,
                                        self.clock() if arrival_ns is None else arrival_ns))
        return True

    def reject(self, reason: str, **fields: Any) -> bool:
        self.counters.control_rejected += 1
        _rl(logging.WARNING, "control_rejected", reason, **fields)
        return False


class Backoff:
    """Exponential back-off: initial, 2x initial, ... capped at maximum; reset on success."""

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


class _SourceThread:
    """A source running in a daemon thread until ``stop`` is set or it runs out."""

    def __init__(self, spec: str, ingest: Ingest, inbox: ControlInbox, stop: threading.Event, *,
                 retry_initial_s: float = 0.5, retry_max_s: float = 10.0) -> None:
        self.ingest = ingest
        self.inbox = inbox
        self.stop = stop
        self.status = SourceStatus(spec)
        self.backoff = Backoff(retry_initial_s, retry_max_s)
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

    def run(self) -> None:
        raise NotImplementedError

    def _failed(self, error: str) -> None:
        """Report a failure and wait out the back-off (returns early on stop)."""
        self.status.state = "retrying"
        self.status.retries += 1
        self.status.last_error = error
        delay = self.backoff.next()
        _rl(logging.WARNING, "source_failed", "source", source=self.status.spec, error=error,
            retry_in_s=round(delay, 3), retries=self.status.retries)
        self.stop.wait(delay)


class FileSource(_SourceThread):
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
        from flexstate.data import source_fps

        native = self.fps or source_fps(self.path)
        if native is None:
            raise ValueError(f"{self.path}: no frame rate of its own; give fps or pace='max'")
        return native * (1.0 if self.pace == "native" else float(self.pace))

    def run(self) -> None:
        from flexstate.data import iter_frames
        from flexstate.errors import DatasetError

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
            self.backoff.reset()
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


class CameraSource(_SourceThread):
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
                    self.backoff.reset()
                    self.ingest.offer_frame(to_grey(np.asarray(img)), seq, time.time_ns())
                    self.status.frames += 1
                    seq += 1
            finally:
                cap.release()
            if not self.stop.is_set():
                self._failed(f"camera {self.target!r} stopped delivering frames")
        # The stream episode, if any, is closed by the pipeline at shutdown.

