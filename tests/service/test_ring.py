"""FrameRing: single-threaded semantics, then a concurrent producer and consumer."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexstate_service.ring import FrameRing

SHAPE = (8, 12)


def frame_for(seq: int) -> np.ndarray:
    # Every pixel depends on seq, and the rows differ, so a half-copied slot shows.
    base = (np.arange(SHAPE[0], dtype=np.int64)[:, None] * 7 + seq * 13) % 251
    return np.broadcast_to(base, SHAPE).astype(np.uint8)


def test_fifo_order_and_drop_newest_when_full() -> None:
    ring = FrameRing(3, SHAPE)
    assert [ring.try_push(frame_for(i), i, 1000 + i) for i in range(5)] == [True, True, True, False, False]
    assert ring.dropped == 2 and ring.pending() == 3
    out = np.zeros((4, *SHAPE), np.uint8)
    seqs = np.zeros(4, np.int64)
    tcs = np.zeros(4, np.int64)
    assert ring.pop_into(out, seqs, tcs, max_n=2) == 2
    assert seqs[:2].tolist() == [0, 1] and tcs[:2].tolist() == [1000, 1001]
    assert np.array_equal(out[1], frame_for(1))
    # Space again: the next push is kept, after the frames already waiting.
    assert ring.try_push(frame_for(9), 9, 0)
    assert ring.pop_into(out, seqs) == 2
    assert seqs[:2].tolist() == [2, 9]
    assert np.array_equal(out[1], frame_for(9))
    assert ring.pending() == 0 and ring.write_count == 4 and ring.read_count == 4


def test_push_bytes_and_shape_checks() -> None:
    ring = FrameRing(2, SHAPE)
    assert ring.try_push_bytes(frame_for(5).tobytes(), 5, 0)
    out = np.zeros((1, *SHAPE), np.uint8)
    ring.pop_into(out)
    assert np.array_equal(out[0], frame_for(5))
    with pytest.raises(ValueError):
        ring.try_push(np.zeros((SHAPE[1], SHAPE[0]), np.uint8), 0, 0)
    with pytest.raises(ValueError):
        ring.try_push(np.zeros(SHAPE, np.float32), 0, 0)
    with pytest.raises(ValueError):
        ring.try_push_bytes(b"\0" * 5, 0, 0)
    with pytest.raises(ValueError):
        ring.release(1)
    assert ring.write_count == 1  # rejected pushes are not stored


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    capacity=st.integers(1, 16),
    n_frames=st.integers(1, 600),
    batches=st.lists(st.integers(1, 9), min_size=1, max_size=8),
    producer_pause_every=st.integers(1, 50),
    consumer_pause_every=st.integers(1, 50),
)
def test_concurrent_producer_consumer(capacity: int, n_frames: int, batches: list[int],
                                      producer_pause_every: int, consumer_pause_every: int) -> None:
    ring = FrameRing(capacity, SHAPE)
    accepted: list[int] = []
    rejected: list[int] = []
    done = threading.Event()

    def produce() -> None:
        for seq in range(n_frames):
            (accepted if ring.try_push(frame_for(seq), seq, seq * 10) else rejected).append(seq)
            if seq % producer_pause_every == 0:
                time.sleep(0)  # let the consumer in at varying points
        done.set()

    got: list[int] = []
    torn = 0
    out = np.zeros((max(batches), *SHAPE), np.uint8)
    seqs = np.zeros(max(batches), np.int64)
    tcs = np.zeros(max(batches), np.int64)
    producer = threading.Thread(target=produce)
    producer.start()
    k = 0
    while not (done.is_set() and ring.pending() == 0):
        n = ring.pop_into(out, seqs, tcs, max_n=batches[k % len(batches)])
        for j in range(n):
            got.append(int(seqs[j]))
            if not np.array_equal(out[j], frame_for(int(seqs[j]))) or tcs[j] != seqs[j] * 10:
                torn += 1
        k += 1
        if k % consumer_pause_every == 0:
            time.sleep(0.0001)
    producer.join()

    assert torn == 0
    assert got == accepted  # each stored frame read once, in order, none invented
    assert len(set(got)) == len(got)
    assert ring.dropped == len(rejected)
    assert sorted(accepted + rejected) == list(range(n_frames))
    assert ring.write_count == len(accepted) == ring.read_count
