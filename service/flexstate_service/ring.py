"""FrameRing: a preallocated single-producer single-consumer ring of frames.

One thread (a source) pushes, one thread (the pipeline) reads. Storage is allocated once:
``capacity`` frame slots of the daemon's frame shape plus per-slot metadata (sequence number,
the sender's capture time, and the arrival time on the daemon's monotonic clock). Two monotonically increasing counters say what is where:
``write_count`` (frames ever stored; only the producer advances it) and ``read_count``
(frames ever released; only the consumer advances it). ``write_count - read_count`` frames
are waiting, in slots ``i % capacity`` for ``read_count <= i < write_count``.

No lock on the hot path: the producer writes a slot *then* publishes it by advancing
``write_count``; the consumer copies slots out *then* frees them by advancing
``read_count``. Each counter has one writer, and CPython makes the int store atomic and
ordered after the slot copy, so a reader never sees a half-written slot. (A free-threaded
build would need explicit barriers here.)

Overflow policy: **drop newest**. When all slots hold unread frames, ``try_push`` discards
the frame being pushed, counts it in ``dropped`` and returns False. Overwriting the oldest
frame instead would race with a consumer that is copying that very slot, and would reorder
the stream; dropping the newest keeps every stored frame intact and in order.
Invariant: ``offered == write_count + dropped``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FrameRing"]


class FrameRing:
    """Parameters
    ----------
    capacity : number of frame slots (>= 1).
    shape : (height, width) of every frame; pushes of any other shape raise ValueError
        (callers validate first and count the rejection as bad input).
    dtype : pixel type, uint8 by default.

    Attributes (consumer reads them for slot ``ring.slot(i)``)
    ----------
    frames : ndarray of shape (capacity, height, width)
    seq, t_capture_ns, t_arrival_ns : int64 arrays of shape (capacity,); t_capture_ns is the
        sender's wall-clock stamp, t_arrival_ns the daemon's ``time.monotonic_ns()`` when the
        frame came (for time-outs: a wall clock can step backwards, NTP).
    dropped : frames discarded because the ring was full (producer side).
    """

    def __init__(self, capacity: int, shape: tuple[int, int], dtype: np.dtype | type = np.uint8) -> None:
        if int(capacity) < 1:
            raise ValueError(f"capacity={capacity!r}: need at least one slot")
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape={shape!r}: must be (height, width) with positive sides")
        self.capacity = int(capacity)
        self.shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(dtype)
        # Touched once here, not by the first frames: a preallocated array is only mapped
        # until written, and the first write into each of its (huge, 2 MB) pages is a page
        # fault on the hot path for the ring's whole first pass (docs/multicam.md, *Findings*).
        self.frames = np.empty((self.capacity, *self.shape), dtype=self.dtype)
        self.frames.fill(0)
        self.seq = np.zeros(self.capacity, dtype=np.int64)
        self.t_capture_ns = np.zeros(self.capacity, dtype=np.int64)
        self.t_arrival_ns = np.zeros(self.capacity, dtype=np.int64)
        self._frame_bytes = self.shape[0] * self.shape[1] * self.dtype.itemsize
        self._write = 0
        self._read = 0
        self.dropped = 0

    # -- counters -------------------------------------------------------------------------
    @property
    def write_count(self) -> int:
        return self._write

    @property
    def read_count(self) -> int:
        return self._read

    def pending(self) -> int:
        """Frames stored and not yet released (a snapshot; it only grows until you release)."""
        return self._write - self._read

    def full(self) -> bool:
        return self._write - self._read >= self.capacity

    def slot(self, i: int) -> int:
        """The slot holding the frame with absolute index ``i``."""
        return i % self.capacity

    # -- producer -------------------------------------------------------------------------
    def try_push(self, frame: np.ndarray, seq: int, t_capture_ns: int, t_arrival_ns: int = 0) -> bool:
        """Copy ``frame`` (shape ``self.shape``) into the next slot; False (and counted) if full."""
        if frame.shape != self.shape or frame.dtype != self.dtype:
            raise ValueError(f"frame of shape {frame.shape} {frame.dtype}, ring holds {self.shape} {self.dtype}")
        w = self._write
        if w - self._read >= self.capacity:
            self.dropped += 1
            return False
        s = w % self.capacity
        np.copyto(self.frames[s], frame)
        self._store_meta(s, seq, t_capture_ns, t_arrival_ns)
        self._write = w + 1  # publish only after the slot is complete
        return True

    def try_push_bytes(self, data: bytes | bytearray | memoryview, seq: int, t_capture_ns: int,
                       t_arrival_ns: int = 0) -> bool:
        """Like try_push, from a buffer of exactly height*width pixels (row-major)."""
        if len(data) != self._frame_bytes:
            raise ValueError(f"buffer of {len(data)} bytes, a frame is {self._frame_bytes}")
        w = self._write
        if w - self._read >= self.capacity:
            self.dropped += 1
            return False
        s = w % self.capacity
        self.frames[s].reshape(-1).view(np.uint8)[:] = np.frombuffer(data, dtype=np.uint8)
        self._store_meta(s, seq, t_capture_ns, t_arrival_ns)
        self._write = w + 1
        return True

    def _store_meta(self, s: int, seq: int, t_capture_ns: int, t_arrival_ns: int) -> None:
        self.seq[s] = seq
        self.t_capture_ns[s] = t_capture_ns
        self.t_arrival_ns[s] = t_arrival_ns

    # -- consumer -------------------------------------------------------------------------
    def release(self, n: int) -> None:
        """Free the ``n`` oldest waiting frames (after copying out what you need)."""
        if n < 0 or n > self._write - self._read:
            raise ValueError(f"release({n}) with {self._write - self._read} frames waiting")
        self._read += n

    def pop_into(self, out: np.ndarray, out_seq: np.ndarray | None = None,
                 out_t_capture_ns: np.ndarray | None = None, max_n: int | None = None) -> int:
        """Copy up to ``max_n`` (default len(out)) waiting frames into ``out`` in order,
        release them, and return how many were copied."""
        n = min(self._write - self._read, len(out) if max_n is None else min(max_n, len(out)))
        r = self._read
        for k in range(n):
            s = (r + k) % self.capacity
            np.copyto(out[k], self.frames[s])
            if out_seq is not None:
                out_seq[k] = self.seq[s]
            if out_t_capture_ns is not None:
                out_t_capture_ns[k] = self.t_capture_ns[s]
        self._read = r + n
        return n
