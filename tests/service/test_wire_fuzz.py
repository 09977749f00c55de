"""Whatever arrives on the wire, the doors into the daemon (Ingest.offer_wire,
ControlInbox.offer_wire) and the recorder answer True or False: nothing raises, and every
frame offered lands in exactly one counter. Property tests over msgpack maps whose values
are anything msgpack carries (huge integers, floats, strings, lists, maps, None, bytes)."""

from __future__ import annotations

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from synthetic import SHAPE

from flexstate_clients.record import Recorder
from flexstate_service.ingest import ControlInbox, Ingest, IngestCounters
from flexstate_service.ring import FrameRing

H, W = SHAPE
scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
                    st.floats(allow_nan=True), st.text(max_size=8), st.binary(max_size=8))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                      | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=6)
int64 = st.integers(min_value=0, max_value=2**63 - 1)
beyond = st.integers(min_value=2**63, max_value=2**64 - 1)   # msgpack carries these too


def mostly(good, bad=values):
    """Usually ``good``, sometimes anything: most messages then get past the first checks."""
    return st.one_of(good, good, good, good, bad)


# Well-formed messages with a field or two gone wrong; sometimes a field is missing.
frame_meta = st.fixed_dictionaries(
    {"v": mostly(st.just(1)), "seq": mostly(int64, st.one_of(beyond, values)),
     "t_capture_ns": mostly(int64, st.one_of(beyond, values)), "shape": mostly(st.just([H, W])),
     "dtype": mostly(st.just("uint8"))},
    optional={"extra": values})
frame_meta = st.one_of(frame_meta, frame_meta, frame_meta.flatmap(
    lambda m: st.sampled_from(sorted(m)).map(lambda k: {x: y for x, y in m.items() if x != k})))
episode = st.fixed_dictionaries(
    {"v": mostly(st.just(1)), "kind": st.sampled_from(["start", "end", "x"]),
     "episode": mostly(st.text(min_size=1, max_size=300))},
    optional={"t_ns": mostly(int64, st.one_of(beyond, values)), "label": mostly(st.text(max_size=300))})
payload_len = mostly(st.just(H * W), st.sampled_from([0, 1, H * W - 1, H * W + 1]))


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(metas=st.lists(st.tuples(frame_meta, payload_len), min_size=1, max_size=8),
       controls=st.lists(episode, max_size=4))
def test_the_daemons_doors_take_anything(metas, controls) -> None:
    ring = FrameRing(16, SHAPE)
    counters = IngestCounters()
    ingest = Ingest(ring, counters)
    inbox = ControlInbox(ingest)
    for msg in controls:
        assert inbox.offer_wire(_pack(msg)) in (True, False)
    accepted = sum(ingest.offer_wire(b"\x01" * n, _pack(meta)) for meta, n in metas)
    assert counters.received == len(metas)
    assert accepted + counters.bad_total() + ring.dropped == len(metas)
    assert ring.pending() == accepted


class _Channel:
    """What Ingest.pull_wire takes from Zenoh: samples with a payload and an attachment,
    ``try_recv`` giving the next or None."""

    class Sample:
        def __init__(self, payload: bytes, attachment: bytes) -> None:
            self.payload, self.attachment = payload, attachment

    def __init__(self, samples: list[tuple[bytes, bytes]]) -> None:
        self.samples = [self.Sample(*x) for x in samples]

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(metas=st.lists(st.tuples(frame_meta, payload_len), min_size=1, max_size=40))
def test_a_pull_counts_every_sample_as_offering_them_one_by_one_does(metas) -> None:
    """The pull's cheap path for samples of no frame size (counted in one step a pull) leaves
    the same counters, by reason, and the same ring as offer_wire sample by sample."""
    samples = [(b"\x01" * n, _pack(meta)) for meta, n in metas]
    one, pulled = IngestCounters(), IngestCounters()
    ring_one, ring_pulled = FrameRing(64, SHAPE), FrameRing(64, SHAPE)
    by_one, by_pull = Ingest(ring_one, one), Ingest(ring_pulled, pulled)
    for payload, att in samples:
        by_one.offer_wire(payload, att)
    n, by_length = by_pull.pull_wire(_Channel(samples), budget_s=10.0)
    assert n == len(samples) and by_length == sum(len(p) != H * W for p, _ in samples)
    assert pulled.received == one.received == len(samples)
    assert pulled.bad == one.bad and pulled.seq_gaps == one.seq_gaps
    assert ring_pulled.write_count == ring_one.write_count and ring_pulled.dropped == ring_one.dropped
    assert list(ring_pulled.seq[:ring_pulled.write_count]) == list(ring_one.seq[:ring_one.write_count])


def test_a_pull_stops_at_its_budget_and_leaves_the_rest_waiting() -> None:
    """Checked every 16 samples: a budget already spent takes 16 and leaves the rest."""
    channel = _Channel([(b"\0", b"") for _ in range(100)])
    counters = IngestCounters()
    n, rejected = Ingest(FrameRing(4, SHAPE), counters).pull_wire(channel, budget_s=0.0)
    assert (n, rejected) == (16, 16) and len(channel.samples) == 84
    assert counters.received == 16 and counters.bad == {"size": 16}


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(metas=st.lists(st.tuples(frame_meta, payload_len), min_size=1, max_size=8),
       controls=st.lists(episode, max_size=4))
def test_the_recorder_takes_anything(tmp_path, metas, controls) -> None:
    rec = Recorder(tmp_path / f"r{np.random.default_rng().integers(1 << 60)}", grace_s=0.0)
    for msg in controls:
        assert rec.on_episode(_pack(msg), 0.0) in (True, False)
    for meta, n in metas:
        assert rec.on_frame(b"\x01" * n, _pack(meta), 0.0) in (True, False)
    rec.poll(1.0)
    rec.close()
    c = rec.counters
    assert c["received"] == len(metas)
    placed = c["recorded"] + c["discarded"] + c["outside_episode"]
    assert placed + c["bad"] == len(metas)
