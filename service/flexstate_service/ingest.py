"""The door into the FrameRing: every frame and episode message is checked here.

- ``Ingest``: validates every frame where it enters (shape, dtype, wire metadata), counts it
  (received, bad by reason) and pushes it into the ring. Frames of another shape or type than
  the daemon's are rejected, never resized: a silent resize would feed the model a picture it
  was not trained on. Zenoh frames are offered by the pipeline thread, which pulls them from
  the subscriber's channel (``Ingest.offer_wire``, daemon.py); a file or camera source
  (sources.py) offers decoded frames from its own thread (``Ingest.offer_frame``).
- ``ControlInbox``: episode start/end messages, validated, stamped with the ring position at
  which they arrived, so the pipeline applies them in order with the frames around them. It
  is made for one ``Ingest`` (its ring and counters), which it tells of every episode message
  from Zenoh (the frames' seq runs begin at starts).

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
from typing import Any

import numpy as np

from flexstate_clients.wire import (
    MAX_ATTACHMENT_BYTES,
    SENDER_CLOCK_BOUND_S,
    WireError,
    applies_before,
    check_episode_msg,
    check_frame_meta,
)
from flexstate_service.logs import RateLimitedLog
from flexstate_service.ring import FrameRing

__all__ = ["MAX_ATTACHMENT_BYTES", "CLOCK_BOUND_NS", "IngestCounters", "Ingest", "ControlEvent",
           "ControlInbox"]

_rl = RateLimitedLog()

# The bound on a sender's clock (wire.applies_before), on the monotonic ns clock of the
# arrival stamps: the pipeline's ordering and the seq runs here use this one value.
CLOCK_BOUND_NS = int(SENDER_CLOCK_BOUND_S * 1e9)


@dataclass
class IngestCounters:
    """Producer-side counts (written by the one producer thread at a time)."""

    received: int = 0
    seq_gaps: int = 0      # Zenoh frames: seq numbers skipped within an episode (Ingest._count_seq)
    bad: dict[str, int] = field(default_factory=dict)
    control_rejected: int = 0
    control_received: int = 0

    def bad_total(self) -> int:
        return sum(self.bad.values())


class Ingest:
    """The one door into the ring. Thread-safe for several producers (a source thread and
    the pipeline thread pulling Zenoh frames could both offer), through a lock that is
    uncontended when frames come from one source; the ring itself stays lock-free between
    producer and consumer. ``clock`` stamps each frame's arrival: monotonic, since the waits
    measured from it must not stall when the host's wall clock steps back."""

    cam: str | None = None    # named in its log lines (the daemon sets it; limited per camera)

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
        # CLOCK_BOUND_NS (seq, t_capture_ns, arrival, gap counted, seq before).
        self._last_wire_seq: int | None = None
        self._run_episode: str | None = None    # the episode whose start began the run, open
        self._run_t_ns: int | None = None       # its start's stamp
        self._run_arrival = 0
        self._prev_last_seq: int | None = None  # the run before, for its late frames
        self._recent: deque[tuple[int, int, int, int, int | None]] = deque(maxlen=4096)

    def _bad(self, reason: str, **fields: Any) -> bool:
        c = self.counters
        c.bad[reason] = c.bad.get(reason, 0) + 1
        _rl(logging.WARNING, "frame_rejected", reason, **fields, cam=self.cam)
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

    def pull_wire(self, channel: Any, budget_s: float, stop: threading.Event | None = None,
                  clock: Callable[[], float] = time.thread_time) -> tuple[int, int]:
        """Offer the frame samples waiting in ``channel`` (a Zenoh handler with ``try_recv``)
        for at most ``budget_s`` of ``clock``, looking at it and at ``stop`` every 16 samples.
        Returns (samples taken, those rejected by their length alone).

        A sample whose payload is not H*W bytes long is no frame of this camera whatever its
        metadata (``offer_wire``'s first check): it is counted here, ``bad`` ``empty`` or
        ``size``, in one step and one (rate-limited) log line a pull, not through a call of
        ``offer_wire`` each (several times cheaper: docs/design.md, *Where a frame goes*), the
        cheapest path for a flood of junk on a camera's key. Every other sample goes through
        ``offer_wire``."""
        frame_bytes, offer = self._frame_bytes, self.offer_wire
        t_end = clock() + budget_s
        n = empty = wrong = 0
        wrong_bytes = 0
        while (sample := channel.try_recv()) is not None:
            payload = sample.payload
            size = len(payload)
            if size == frame_bytes:
                offer(payload, sample.attachment)
            elif size == 0:
                empty += 1
            else:
                wrong += 1
                wrong_bytes = size
            n += 1
            if n % 16 == 0 and (clock() >= t_end or (stop is not None and stop.is_set())):
                break
        if empty or wrong:
            self._bad_sizes(empty, wrong, wrong_bytes)
        return n, empty + wrong

    def _bad_sizes(self, empty: int, wrong: int, wrong_bytes: int) -> None:
        """Count ``empty`` + ``wrong`` samples received and rejected (``received`` first,
        then ``bad``, as ``offer_wire`` does: a status snapshot reads ``bad`` before
        ``received``, so it never sees a reject it has not seen arrive)."""
        with self._lock:
            c = self.counters
            c.received += empty + wrong
            for reason, k in (("empty", empty), ("size", wrong)):
                if k:
                    c.bad[reason] = c.bad.get(reason, 0) + k
            if empty:
                _rl(logging.WARNING, "frame_rejected", "empty", bytes=0, frames=empty, cam=self.cam)
            if wrong:
                _rl(logging.WARNING, "frame_rejected", "size", bytes=wrong_bytes, expected=self._frame_bytes,
                    frames=wrong, cam=self.cam)

    def offer_wire(self, payload: Sized, attachment: Sized | None) -> bool:
        """A frame sample from Zenoh: raw pixels + msgpack metadata (wire.check_frame_meta).

        ``payload`` and ``attachment`` are bytes or ``zenoh.ZBytes`` (anything with ``len``
        and ``to_bytes``): sizes are checked first, on the sample as it came, and only what
        can be a frame of this camera is copied and decoded. A payload of another size than
        H*W is no frame of ours, and an attachment over ``MAX_ATTACHMENT_BYTES`` is no frame
        metadata: decoding a 60 MB msgpack attachment first held the GIL for seconds and
        froze the pipeline."""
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
        if self._run_t_ns is not None and not applies_before(self._run_t_ns, self._run_arrival, t, t_rx,
                                                             CLOCK_BOUND_NS):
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
            while recent and t_rx - recent[0][2] >= CLOCK_BOUND_NS:
                recent.popleft()
            recent.append((seq, t, t_rx, gap, last))

    def episode_mark(self, kind: str, episode: str, t_ns: int | None, arrival: int) -> None:
        """An episode message this Ingest's ControlInbox took in (its thread)."""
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
        # This run's frames that arrived shortly before the start (within the bound) but that
        # the start applies before (stamped after it) are the new run's first frames.
        moved, kept = [], []
        for r in self._recent if t_ns is not None else ():
            (moved if applies_before(t_ns, arrival, r[1], r[2], CLOCK_BOUND_NS)
             and arrival - r[2] < CLOCK_BOUND_NS else kept).append(r)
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
    (docs/design.md, *Design reasons*), so the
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
    """Bounded FIFO of episode events, written by the pipeline thread pulling Zenoh's episode
    channel (or by a source's thread), read by the pipeline. deque append/popleft are atomic
    in CPython; the bound is checked here. One ``Ingest``'s: its ring (an event's position),
    its counters, and its seq runs, told of every episode message from Zenoh."""

    cam: str | None = None    # named in its log lines (the daemon sets it)

    def __init__(self, ingest: Ingest, capacity: int = 1024,
                 clock: Callable[[], int] | None = None) -> None:
        self.ingest = ingest
        self.ring = ingest.ring
        self.counters = ingest.counters
        self.capacity = capacity
        # Arrival stamps, on the ingest's monotonic clock (events are compared with frames).
        self.clock = ingest.clock if clock is None else clock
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
        self.ingest.episode_mark(msg["kind"], msg["episode"], t_ns, arrival)  # seq runs begin at starts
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
        _rl(logging.WARNING, "control_rejected", reason, **fields, cam=self.cam)
        return False
