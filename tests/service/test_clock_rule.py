"""The one ordering rule for episode messages and frames (``wire.applies_before``: the
sender's clock, bounded by arrival, with one bound, ``wire.SENDER_CLOCK_BOUND_S``), on a
hand-worked case, and the three places that order by it -- the pipeline, the ingest's seq
runs (``seq_gaps``) and ``flexstate record`` -- placing the same stream the same way."""

from __future__ import annotations

from typing import Any

import pytest
from synthetic import SHAPE, train_tiny_model

from flexstate_clients import wire
from flexstate_clients.record import GRACE_S, Recorder
from flexstate_service.ingest import CLOCK_BOUND_NS, ControlInbox, Ingest, IngestCounters
from flexstate_service.pipeline import Pipeline, PipelineConfig
from flexstate_service.ring import FrameRing
from synth import ellipse_sequence

MS = 1_000_000
T = 1_700_000_000 * 10**9     # start B's stamp, on the sender's clock (ns)


def test_the_rule_by_hand() -> None:
    bound = 500
    # An event stamped 1000 that arrived at 10_000 (the receiver's clock, here in "ms").
    assert wire.applies_before(1000, 10_000, 1000, 9_000, bound)        # captured at its stamp: after it
    assert wire.applies_before(1000, 10_000, 1001, 9_000, bound)        # ... or later, however early it came
    assert not wire.applies_before(1000, 10_000, 999, 9_000, bound)     # captured before, came before
    assert not wire.applies_before(1000, 10_000, 999, 10_499, bound)    # captured before, came 499 after
    assert wire.applies_before(1000, 10_000, 999, 10_500, bound)        # came `bound` after: after it
    assert wire.applies_before(1000, 10_000, 0, 99_000, bound)          # whatever its stamp
    # One bound, in the units each side keeps its arrivals in.
    assert CLOCK_BOUND_NS == int(wire.SENDER_CLOCK_BOUND_S * 1e9) == 500_000_000
    assert GRACE_S == wire.SENDER_CLOCK_BOUND_S


# The stream, in arrival order (arrival in s on the receiver's monotonic clock): episode A is
# open; start B is stamped T and arrives at 5.0 s. Worked out by hand with the rule:
#   f1 seq 10, captured T-2 ms, arrived 4.99 s: before B's stamp, came before it   -> A
#   f2 seq 12, captured T-1 ms, arrived 5.30 s: before the stamp, 0.30 s late     -> A (a hole: 11)
#   f3 seq 20, captured T-400 ms (its clock stepped), arrived 5.50 s: 0.5 s after -> B (the bound)
#   f4 seq 21, captured T+1 ms, arrived 5.51 s                                     -> B
# So A holds f0 + f1 + f2 (one hole in its numbering) and B holds f3 + f4 (none).
START_A = ("start", "A", T - 1000 * MS, 4.0)
FRAMES = [(0, 9, T - 3 * MS, 4.98), (1, 10, T - 2 * MS, 4.99), (2, 12, T - 1 * MS, 5.30),
          (3, 20, T - 400 * MS, 5.50), (4, 21, T + 1 * MS, 5.51)]      # (frame, seq, t_capture_ns, arrival)
START_B = ("start", "B", T, 5.0)
END_B = ("end", "B", T + 10 * MS, 5.6)
EXPECTED = {"A": 3, "B": 2}


def _stream() -> list[tuple[float, str, Any]]:
    """Every message of the stream with its arrival, in arrival order."""
    items: list[tuple[float, str, Any]] = [(START_A[3], "episode", START_A), (START_B[3], "episode", START_B),
                                          (END_B[3], "episode", END_B)]
    items += [(f[3], "frame", f) for f in FRAMES]
    return sorted(items, key=lambda x: x[0])


def _episode(kind: str, ep: str, t_ns: int) -> bytes:
    return wire.episode_msg(kind, ep, t_ns, "widen")


@pytest.fixture(scope="module")
def frames():
    return ellipse_sequence("widen", len(FRAMES), seed=3)


def test_the_pipeline_and_the_seq_runs_order_the_stream_by_the_rule(frames) -> None:
    now = [0]
    ring, counters = FrameRing(16, SHAPE), IngestCounters()
    ingest = Ingest(ring, counters, clock=lambda: now[0])
    inbox = ControlInbox(ingest)

    class Sink:
        finals: dict[str, int] = {}

        def belief(self, msg: dict[str, Any], packed: bytes) -> None: ...

        def decision(self, msg: dict[str, Any], packed: bytes) -> None:
            if msg["kind"] == "final":
                self.finals[msg["episode"]] = msg["n_processed"]

    sink = Sink()
    pipe = Pipeline(train_tiny_model(), ring, inbox, sink, PipelineConfig(cam="c", stride=1, seed=0),
                    monotonic=lambda: now[0])
    for arrival, what, item in _stream():
        now[0] = int(arrival * 1e9)
        if what == "episode":
            assert inbox.offer_wire(_episode(*item[:3]))
        else:
            k, seq, t, _ = item
            assert ingest.offer_wire(frames[k].tobytes(), wire.frame_meta(seq, t, *SHAPE))
    now[0] = int(10 * 1e9)        # long after: every grace has passed
    while pipe.run_once():
        pass
    pipe.run_once()
    assert sink.finals == EXPECTED
    assert counters.seq_gaps == 1                     # A's hole (seq 11); B's run starts at f3
    c = pipe.counter_snapshot()
    assert c["processed"] == len(FRAMES) and c["bad"] == 0 and c["outside_episode"] == 0, c


def test_the_recorder_orders_the_stream_by_the_same_rule(tmp_path, frames) -> None:
    rec = Recorder(tmp_path, fps=1000)
    for arrival, what, item in _stream():
        if what == "episode":
            assert rec.on_episode(_episode(*item[:3]), arrival)
        else:
            k, seq, t, _ = item
            assert rec.on_frame(frames[k].tobytes(), wire.frame_meta(seq, t, *SHAPE), arrival)
    rec.poll(10.0)
    rec.close()
    kept = {e["episode"]: e for e in rec.kept}
    assert {k: e["frames"] for k, e in kept.items()} == EXPECTED
    assert kept["A"]["seq_gaps"] == 1 and kept["B"]["seq_gaps"] == 0
