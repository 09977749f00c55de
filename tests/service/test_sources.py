"""Sources and the ring's producer side: validation, pacing, retry with back-off.

The camera is hardware, so ``FakeCapture`` stands in for ``cv2.VideoCapture``: it plays a
real video file the test writes, and can refuse to open or "unplug" on a script.
"""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
from synthetic import SHAPE

from flexstate_clients import wire
from flexstate_service.ingest import ControlInbox, Ingest, IngestCounters
from flexstate_service.ring import FrameRing
from flexstate_service.sources import CameraSource, FileSource, RetryDelay
from synth import ellipse_sequence, write_video


def make(capacity: int = 256, shape: tuple[int, int] = SHAPE):
    ring = FrameRing(capacity, shape)
    counters = IngestCounters()
    ingest = Ingest(ring, counters)
    return ring, counters, ingest, ControlInbox(ingest)


def drain(ring: FrameRing) -> tuple[np.ndarray, np.ndarray]:
    out = np.zeros((ring.pending(), *ring.shape), np.uint8)
    seqs = np.zeros(len(out), np.int64)
    ring.pop_into(out, seqs)
    return out, seqs


def test_ingest_wire_validation() -> None:
    ring, counters, ingest, _ = make(capacity=2)
    H, W = SHAPE
    img = ellipse_sequence("widen", 1)[0]
    assert ingest.offer_wire(img.tobytes(), wire.frame_meta(5, 123, H, W))
    assert not ingest.offer_wire(b"", wire.frame_meta(6, 0, H, W))
    assert not ingest.offer_wire(img.tobytes(), None)
    assert not ingest.offer_wire(img.tobytes(), b"\x93garbage")
    assert not ingest.offer_wire(img[:32].tobytes(), wire.frame_meta(7, 0, H // 2, W))  # another size
    assert not ingest.offer_wire(img.tobytes()[:-1], wire.frame_meta(8, 0, H, W))       # size mismatch
    assert not ingest.offer_wire(img.tobytes(), wire.frame_meta(8, 0, H * 2, W // 2))   # same bytes, another shape
    assert ingest.offer_wire(img.tobytes(), wire.frame_meta(9, 0, H, W))
    assert not ingest.offer_wire(img.tobytes(), wire.frame_meta(10, 0, H, W))  # ring full: dropped
    assert counters.received == 9
    assert counters.bad == {"empty": 1, "wire": 2, "size": 2, "shape": 1}
    assert ring.dropped == 1
    frames, seqs = drain(ring)
    assert seqs.tolist() == [5, 9] and np.array_equal(frames[0], img)
    assert ring.t_capture_ns[0] == 123


def test_ingest_checks_sizes_before_it_copies_or_decodes() -> None:
    """What cannot be a frame of this camera is rejected by its size alone: the payload must
    be H*W bytes and the attachment small. Garbage behind a wrong size is never decoded (it
    would be a "wire" error), and Zenoh's ZBytes are only copied once they pass."""
    import msgpack
    import zenoh

    ring, counters, ingest, _ = make(capacity=4)
    H, W = SHAPE
    img = ellipse_sequence("widen", 1)[0].tobytes()
    huge = msgpack.packb({"x": [0] * 100_000})            # 100 kB of metadata: no frame's
    assert not ingest.offer_wire(b"\0", b"\xc1 never decoded")
    assert not ingest.offer_wire(zenoh.ZBytes(b"\0"), zenoh.ZBytes(wire.frame_meta(0, 0, 1, 1)))
    assert not ingest.offer_wire(img, huge)
    assert not ingest.offer_wire(zenoh.ZBytes(img), zenoh.ZBytes(huge))
    assert ingest.offer_wire(zenoh.ZBytes(img), zenoh.ZBytes(wire.frame_meta(1, 5, H, W)))
    assert counters.bad == {"size": 2, "attachment_size": 2} and counters.received == 5
    frames, seqs = drain(ring)
    assert seqs.tolist() == [1] and frames[0].tobytes() == img and ring.t_capture_ns[0] == 5


def test_ingest_counts_holes_in_the_senders_numbering() -> None:
    ring, counters, ingest, _ = make(capacity=16)
    H, W = SHAPE
    img = ellipse_sequence("widen", 1)[0].tobytes()
    for seq in (3, 4, 7, 8):                  # 5 and 6 never arrive
        assert ingest.offer_wire(img, wire.frame_meta(seq, 0, H, W))
    assert counters.seq_gaps == 2
    ingest.offer_wire(img[:-1], wire.frame_meta(9, 0, H, W))     # unreadable: its seq is unknown
    ingest.offer_wire(img, wire.frame_meta(12, 0, H, W))
    assert counters.seq_gaps == 2 + 3 and counters.bad == {"size": 1}
    ingest.offer_wire(img, wire.frame_meta(0, 0, H, W))          # a restarted sender: no hole
    ingest.offer_wire(img, wire.frame_meta(13, 0, H, W))
    assert counters.seq_gaps == 5


def test_ingest_frame_checks_dtype_and_shape() -> None:
    ring, counters, ingest, _ = make()
    assert not ingest.offer_frame(np.zeros(SHAPE, np.float32), 0, 0)
    assert not ingest.offer_frame(np.zeros((10, 10), np.uint8), 1, 0)
    assert ingest.offer_frame(np.zeros(SHAPE, np.uint8), 2, 0)
    assert counters.bad == {"dtype": 1, "shape": 1} and ring.pending() == 1


def test_file_source_passes_seq_and_episodes(tmp_path) -> None:
    frames = ellipse_sequence("widen", 12, seed=2)
    clip = write_video(tmp_path / "c.avi", frames, fps=50)
    ring, counters, ingest, inbox = make(capacity=4)   # smaller than the file: pace=max must wait
    stop = threading.Event()
    src = FileSource(clip, ingest, inbox, stop, pace="max", loop=2, episode_per_pass=True)
    got: list[int] = []
    imgs: list[np.ndarray] = []
    src.start()
    out = np.zeros((4, *SHAPE), np.uint8)
    seqs = np.zeros(4, np.int64)
    while not (src.finished.is_set() and ring.pending() == 0):
        n = ring.pop_into(out, seqs)
        got += seqs[:n].tolist()
        imgs += [o.copy() for o in out[:n]]
        time.sleep(0.001)
    src.join(1)
    assert got == list(range(24)) and ring.dropped == 0
    assert np.array_equal(np.stack(imgs[:12]), frames)  # lossless file, same pixels
    ev = [(e.kind, e.episode, e.position) for e in inbox.events]
    assert ev == [("start", "c#0", 0), ("end", "c#0", 12), ("start", "c#1", 12), ("end", "c#1", 24)]
    assert src.status.state == "done" and src.status.frames == 24 and counters.received == 24


def test_file_source_frame_folder_at_its_rate(tmp_path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    frames = ellipse_sequence("heighten", 10, seed=3)
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    ring, _, ingest, inbox = make()
    stop = threading.Event()
    src = FileSource(folder, ingest, inbox, stop, pace="native", fps=100.0)
    t0 = time.perf_counter()
    src.start()
    src.finished.wait(5)
    elapsed = time.perf_counter() - t0
    assert elapsed >= 9 / 100  # frame i is not emitted before i / fps
    out, seqs = drain(ring)
    assert seqs.tolist() == list(range(10)) and np.array_equal(out, frames)


def test_missing_file_is_retried_with_backoff_not_fatal(tmp_path) -> None:
    ring, _, ingest, inbox = make()
    stop = threading.Event()
    path = tmp_path / "later.avi"
    src = FileSource(path, ingest, inbox, stop, pace="max", retry_initial_s=0.02, retry_max_s=0.05)
    src.start()
    t_end = time.monotonic() + 5
    while src.status.retries < 3 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert src.status.state == "retrying" and src.status.retries >= 3
    assert "no such video file" in src.status.last_error
    write_video(path, ellipse_sequence("widen", 5), fps=50)   # the file appears: it recovers
    assert src.finished.wait(5)
    assert src.status.state == "done" and ring.pending() == 5


def test_backoff_doubles_to_the_cap() -> None:
    b = RetryDelay(0.5, 3.0)
    assert [b.next() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    b.reset()
    assert b.next() == 0.5


class FakeCapture:
    """Stands in for cv2.VideoCapture: plays a real video file (as BGR, like a camera),
    refuses to open ``fail_opens`` times, and "unplugs" after ``unplug_after`` frames of the
    first successful opening."""

    opens = 0

    def __init__(self, path: str, *, fail_opens: int = 0, unplug_after: int | None = None) -> None:
        type(self).opens += 1
        self._ok = type(self).opens > fail_opens
        self._cap = cv2.VideoCapture(path) if self._ok else None
        self._left = unplug_after if type(self).opens == fail_opens + 1 else None

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self._ok and self._cap.isOpened()

    def read(self):
        if self._left is not None:
            if self._left <= 0:
                return False, None
            self._left -= 1
        ok, img = self._cap.read()
        if not ok:  # loop the file like a camera that never ends
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = self._cap.read()
        return ok, img

    def release(self) -> None:
        if self._cap is not None:
            self._cap.release()


def test_camera_reconnects_after_failures(tmp_path) -> None:
    frames = ellipse_sequence("widen", 8, seed=4)
    clip = str(write_video(tmp_path / "cam.avi", frames, fps=100))
    FakeCapture.opens = 0
    ring, counters, ingest, inbox = make(capacity=64)
    stop = threading.Event()
    src = CameraSource(0, ingest, inbox, stop, episode_per_stream=True, max_read_failures=3,
                       retry_initial_s=0.01, retry_max_s=0.02,
                       capture_factory=lambda target: FakeCapture(clip, fail_opens=2, unplug_after=5))
    src.start()
    t_end = time.monotonic() + 5
    while ring.pending() < 20 and time.monotonic() < t_end:
        time.sleep(0.005)
    stop.set()
    src.join(2)
    # Two failed opens, one unplug, each retried; frames kept coming after the reconnect.
    assert FakeCapture.opens >= 4 and src.status.retries == 3
    out, seqs = drain(ring)
    assert len(seqs) >= 20 and seqs.tolist() == list(range(len(seqs)))  # seq counts across reconnects
    assert np.array_equal(out[:5], frames[:5])  # BGR camera frames arrive grey
    assert np.array_equal(out[5:13], frames)    # after the reconnect, from the top
    assert [(e.kind, e.origin) for e in inbox.events] == [("start", "source")]
    assert counters.bad == {}
    assert src.status.state == "stopped"


class _Clock:
    """The arrival clock, stepped by the test (Ingest and ControlInbox share it)."""

    def __init__(self) -> None:
        self.ns = 10**12

    def __call__(self) -> int:
        return self.ns


def test_ingest_counts_seq_gaps_per_episode_never_from_a_rejected_frame() -> None:
    """seq_gaps counts per episode: a publisher restarting its numbering at a start (which
    the README allows) still has its losses counted; a frame rejected (another shape, the
    same bytes) with seq 2**63-1 moves nothing; a jump between two episodes is no hole."""
    import zenoh

    H, W = SHAPE
    clock = _Clock()
    ring = FrameRing(256, SHAPE)
    counters = IngestCounters()
    ingest = Ingest(ring, counters, clock=clock)
    inbox = ControlInbox(ingest)
    img = ellipse_sequence("widen", 1)[0].tobytes()

    def frame(seq: int, t: int, shape: tuple[int, int] = (H, W)) -> bool:
        clock.ns += 1_000_000
        return ingest.offer_wire(zenoh.ZBytes(img), zenoh.ZBytes(wire.frame_meta(seq, t, *shape)))

    def episode(kind: str, ep: str, t: int) -> bool:
        clock.ns += 1_000_000
        return inbox.offer_wire(wire.episode_msg(kind, ep, t))

    assert episode("start", "one", 100)
    for seq in range(0, 10):
        assert frame(seq, 100 + seq)
    assert not frame(2**63 - 1, 110, (H * 2, W // 2))      # rejected: another shape
    for seq in range(20, 30):                               # 10 lost
        assert frame(seq, 100 + seq)
    assert episode("end", "one", 130)
    assert counters.seq_gaps == 10
    assert episode("start", "two", 200)
    for seq in (*range(0, 5), *range(15, 20)):              # numbering restarted; 10 lost
        assert frame(seq, 200 + seq)
    assert episode("end", "two", 220)
    assert counters.seq_gaps == 20
    assert episode("start", "three", 300)                   # numbering goes on: no hole between
    for seq in range(1000, 1005):
        assert frame(seq, 300 + seq)
    assert counters.seq_gaps == 20 and counters.bad == {"shape": 1}
    frame(1003, 2000)                 # not above the last: the pipeline rejects it (seq)
    frame(1007, 2001)
    assert counters.seq_gaps == 20 + 2


def test_ingest_seq_runs_follow_the_senders_clock_and_the_pipelines_start_rules() -> None:
    """Zenoh does not order the episode key with the frames: a start that arrives after its
    first frames takes back the hole they were counted as; late frames of the episode before
    count there. The open episode's start again (a resend) begins no new run, the same id
    stamped later does (the pipeline's rules)."""
    import zenoh

    H, W = SHAPE
    clock = _Clock()
    ring = FrameRing(256, SHAPE)
    counters = IngestCounters()
    ingest = Ingest(ring, counters, clock=clock)
    inbox = ControlInbox(ingest)
    img = ellipse_sequence("widen", 1)[0].tobytes()

    def frame(seq: int, t: int) -> None:
        clock.ns += 1_000_000
        assert ingest.offer_wire(zenoh.ZBytes(img), zenoh.ZBytes(wire.frame_meta(seq, t, H, W)))

    def episode(kind: str, ep: str, t: int) -> None:
        clock.ns += 1_000_000
        assert inbox.offer_wire(wire.episode_msg(kind, ep, t))

    episode("start", "a", 100)
    for seq in range(50, 60):
        frame(seq, 100 + seq)
    episode("end", "a", 160)
    for seq in (500, 501, 503):        # b's first frames, before its start; 502 lost
        frame(seq, 200 + seq)
    episode("start", "b", 700)
    assert counters.seq_gaps == 1      # not 500 - 59 - 1 + 1
    frame(505, 705)                    # 504 lost
    frame(60, 160)                     # a late frame of a, stamped before b's start
    frame(62, 162)                     # 61 lost, in a
    frame(506, 706)
    assert counters.seq_gaps == 3
    episode("start", "b", 700)         # b's start again: refused by the pipeline, no new run
    frame(508, 708)                    # 507 lost
    assert counters.seq_gaps == 4
    episode("start", "b", 800)         # b begun anew: a new run
    frame(0, 800)
    frame(3, 803)                      # 1, 2 lost
    assert counters.seq_gaps == 6
    episode("start", "c", 2**63 - 1)   # an absurd stamp: frames that came 0.5 s after are c's
    frame(4, 804)
    clock.ns += 600_000_000
    frame(0, 900)
    frame(2, 902)                      # 1 lost, in c
    assert counters.seq_gaps == 7
    assert counters.bad == {}
