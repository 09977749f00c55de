"""The pipeline without Zenoh: frames pushed into a real ring, messages collected from the
sink. Episodes, ordering by sender time, decimation, batching, motion, max length, drain."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from synthetic import SHAPE, train_tiny_flex_model, train_tiny_model

from flexstate_clients import wire
from flexstate_service.ingest import ControlInbox, Ingest, IngestCounters
from flexstate_service.pipeline import Pipeline, PipelineConfig
from flexstate_service.ring import FrameRing
from synth import ellipse_sequence


class ListSink:
    def __init__(self) -> None:
        self.beliefs: list[dict[str, Any]] = []
        self.decisions: list[dict[str, Any]] = []

    def belief(self, msg: dict[str, Any], packed: bytes) -> None:
        assert wire.check_belief(packed) == msg
        self.beliefs.append(msg)

    def decision(self, msg: dict[str, Any], packed: bytes) -> None:
        assert wire.check_decision(packed) == msg
        self.decisions.append(msg)

    def finals(self) -> list[dict[str, Any]]:
        return [d for d in self.decisions if d["kind"] == "final"]


@pytest.fixture(scope="module")
def model():
    return train_tiny_model()


class Rig:
    def __init__(self, model, **kw: Any) -> None:
        self.ring = FrameRing(kw.pop("capacity", 256), SHAPE)
        self.counters = IngestCounters()
        self.inbox = ControlInbox(Ingest(self.ring, self.counters))
        self.sink = ListSink()
        config = PipelineConfig(cam="c", stride=kw.pop("stride", model.config.stride), seed=model.config.seed,
                                **kw)
        self.pipe = Pipeline(model, self.ring, self.inbox, self.sink, config)

    def push(self, frames: np.ndarray, seq0: int = 0, t0: int = 1000) -> None:
        for i, f in enumerate(frames):
            self.counters.received += 1
            # t_receive 0: long ago, so frames outside an episode are not held for a start
            assert self.ring.try_push(f, seq0 + i, t0 + seq0 + i, 0)

    def run(self) -> None:
        while self.pipe.run_once():
            pass
        self.pipe.run_once()

    def counters_add_up(self) -> dict[str, Any]:
        c = self.pipe.counter_snapshot()
        assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                                 + c["outside_episode"] + c["pending"])
        return c


@pytest.mark.parametrize("batch", [1, 3, 32])
def test_beliefs_match_the_offline_model_at_any_batch_size(model, batch: int) -> None:
    frames = ellipse_sequence("widen", 30, seed=12)
    rig = Rig(model, batch=batch)
    rig.inbox.offer("start", "e", "widen")
    rig.push(frames)
    rig.inbox.offer("end", "e")
    rig.run()
    want = model.classify_frames(frames[::2], rng=np.random.default_rng(model.config.seed))
    np.testing.assert_allclose([b["posterior"] for b in rig.sink.beliefs], want.trace, rtol=1e-9, atol=1e-12)
    assert [b["frame"] for b in rig.sink.beliefs] == list(range(0, 30, 2))
    (final,) = rig.sink.finals()
    assert final["action"] == want.action and final["posterior"] == pytest.approx(want.posterior, rel=1e-9)
    c = rig.counters_add_up()
    assert c["processed"] == 15 and c["decimated"] == 15 and c["pending"] == 0


@pytest.mark.parametrize("batch", [1, 5])
def test_flex_method_beliefs_and_decisions_match_classify(batch: int) -> None:
    """The daemon's path (batched evidence, one step a frame) gives flexstate's own method
    exactly what ``classify`` gives, early and final decisions included."""
    model = train_tiny_flex_model()
    n_early = 0
    for action, seed in (("widen", 31), ("heighten", 32)):
        frames = ellipse_sequence(action, 40, seed=seed)
        rig = Rig(model, batch=batch, stride=model.stride)
        rig.inbox.offer("start", "e", action)
        rig.push(frames)
        rig.inbox.offer("end", "e")
        rig.run()
        want = model.classify_frames(frames[:: model.stride])
        np.testing.assert_allclose([b["posterior"] for b in rig.sink.beliefs], want.trace, rtol=1e-12)
        assert all(b["model_id"] == model.model_id and b["novel"] is False for b in rig.sink.beliefs)
        (final,) = rig.sink.finals()
        assert final["action"] == want.action == action and final["model_id"] == model.model_id
        early = [d for d in rig.sink.decisions if d["kind"] == "early"]
        if want.decision is None:
            assert early == []
        else:
            assert [(d["action"], d["frame"]) for d in early] == [(want.decision.action, want.decision.frame)]
            assert early[0]["probability"] == pytest.approx(want.decision.probability)
            n_early += 1
    assert n_early >= 1, "the early path must be exercised"


@pytest.mark.parametrize("batch", [1, 16])
def test_events_method_final_decisions_match_classify(batch: int) -> None:
    """The fold-event method in the daemon's path: a belief of 1/A on every frame, no early
    decision, and at the episode's end the decision and belief ``classify`` gives."""
    from flexstate.methods.events.eventmethod import EventMethodModel
    from synth import FOLD_ACTIONS, make_folds

    rng = np.random.default_rng(5)
    model = EventMethodModel.fit([make_folds(a, rng) for a in FOLD_ACTIONS for _ in range(5)],
                                 [a for a in FOLD_ACTIONS for _ in range(5)])
    for action in FOLD_ACTIONS:
        frames = make_folds(action, rng)
        rig = Rig(model, batch=batch, capacity=512)
        rig.inbox.offer("start", "e", action)
        rig.push(frames)
        rig.inbox.offer("end", "e")
        rig.run()
        want = model.classify_frames(frames)
        assert len(rig.sink.beliefs) == len(frames)
        assert all(b["posterior"] == [0.5, 0.5] for b in rig.sink.beliefs)
        assert [d["kind"] for d in rig.sink.decisions] == ["final"]
        (final,) = rig.sink.finals()
        assert final["action"] == want.action == action and final["model_id"] == model.model_id
        assert final["probability"] == pytest.approx(want.final.probability)
        assert final["posterior"] == pytest.approx(want.posterior)
        rig.counters_add_up()


def test_flex_at_every_frame_keeps_the_models_clock() -> None:
    """A daemon processing every frame (stride 1) with a model trained at stride 2 steps the
    read-out on the model's clock: a new belief every second frame, the same one between, the
    same answer as at the model's stride, and no episode flagged novel."""
    model = train_tiny_flex_model()
    assert model.stride == 2
    for action, seed in (("widen", 41), ("heighten", 42)):
        frames = ellipse_sequence(action, 40, seed=seed)
        rig = Rig(model, stride=1)
        rig.inbox.offer("start", "e", action)
        rig.push(frames)
        rig.inbox.offer("end", "e")
        rig.run()
        post = [b["posterior"] for b in rig.sink.beliefs]
        assert len(post) == 40 and all(post[i] == post[i + 1] for i in range(0, 40, 2))
        (final,) = rig.sink.finals()
        want = model.classify_frames(frames[::2])
        assert final["action"] == want.action == action
        assert not any(b["novel"] for b in rig.sink.beliefs)


def test_a_novel_episode_ends_unknown(model) -> None:
    """An episode of an action the model never saw (a small square sliding along the top, not
    an ellipse deforming in the middle) ends with action "unknown", reason "novel". (An early
    decision may come first: the flag needs its frames of evidence, and on this tiny training
    set the first frames' threshold is high.)"""
    flex = train_tiny_flex_model()
    square = np.zeros((40, *SHAPE), np.uint8)
    for t in range(40):
        square[t, 5:15, 2 + t:12 + t] = 200

    def run(model):
        rig = Rig(model, stride=model.stride)
        rig.inbox.offer("start", "e")
        rig.push(square)
        rig.inbox.offer("end", "e")
        rig.run()
        (final,) = rig.sink.finals()
        return rig, final

    # The read-out's own novelty (the scene check off).
    scene, flex.scene = flex.scene, None
    try:
        rig, final = run(flex)
    finally:
        flex.scene = scene
    assert final["action"] == "unknown" and final["reason"] == "novel"
    assert rig.sink.beliefs[-1]["novel"] is True
    # Its scene (a dark frame, the object at the top) is unlike the ellipses' too: flagged from
    # the first belief on, with the reason, which the final decision repeats; in a novel scene
    # the final answer still comes (the read-out's novelty there is the scene's).
    rig, final = run(flex)
    assert rig.sink.beliefs[0]["novel"] is True and rig.sink.beliefs[0]["unknown_reason"] == "novel_scene"
    assert final["unknown_reason"] == "novel_scene" and final["reason"] == "end"   # not "novel"
    assert final["action"] in flex.actions
    assert not any(d["kind"] == "early" for d in rig.sink.decisions)


def test_control_events_are_ordered_by_sender_time(model) -> None:
    frames = ellipse_sequence("heighten", 40, seed=1)
    rig = Rig(model, stride=1)
    # The start and the end both arrive before most of their frames (Zenoh reorders keys).
    rig.inbox.offer("start", "e", t_ns=1000 + 5)
    rig.push(frames[:10])
    rig.inbox.offer("end", "e", t_ns=1000 + 20)
    rig.push(frames[10:], seq0=10)
    rig.run()
    assert [b["frame"] for b in rig.sink.beliefs] == list(range(5, 20))
    c = rig.counters_add_up()
    assert c["outside_episode"] == 5 + 20 and c["processed"] == 15


def test_seq_must_increase_and_resets_at_start(model) -> None:
    f = ellipse_sequence("widen", 10, seed=2)
    rig = Rig(model, stride=1)
    rig.inbox.offer("start", "a")
    rig.push(f[:5], seq0=10)
    for seq in (12, 15, 15):  # out of order, fine, duplicate
        rig.counters.received += 1
        rig.ring.try_push(f[5], seq, 0, 0)
    rig.run()
    rig.inbox.offer("start", "b")   # a new episode: seq may start over
    rig.push(f[:3], seq0=0)
    rig.run()
    assert [b["frame"] for b in rig.sink.beliefs if b["episode"] == "a"] == [10, 11, 12, 13, 14, 15]
    assert [b["frame"] for b in rig.sink.beliefs if b["episode"] == "b"] == [0, 1, 2]
    c = rig.counters_add_up()
    assert c["bad_reasons"] == {"seq": 2}
    assert [d["reason"] for d in rig.sink.finals()] == ["superseded"]


def test_motion_starts_and_stillness_ends_an_episode(model) -> None:
    still = np.repeat(ellipse_sequence("widen", 1, seed=5), 10, axis=0)
    moving = ellipse_sequence("widen", 30, seed=6)   # jitters by a few pixels every frame
    still_after = np.repeat(moving[-1:], 12, axis=0)
    rig = Rig(model, stride=1, episode_mode="motion", motion_threshold=2.0, still_threshold=0.5,
              still_frames=5)
    rig.push(np.concatenate([still, moving, still_after]))
    rig.run()
    (final,) = rig.sink.finals()
    assert final["episode"] == "motion-1" and final["reason"] == "stillness"
    assert final["first_frame"] == 10
    # Still frames 40..43 are still scored; the 5th still one (44) ends it before it is taken.
    assert final["frame"] == 43 and final["n_processed"] == 34
    c = rig.counters_add_up()
    assert c["outside_episode"] == 10 + 8 and c["episodes"] == 1


def test_max_episode_frames_ends_it(model) -> None:
    rig = Rig(model, stride=2, max_episode_frames=10)
    rig.inbox.offer("start", "long")
    rig.push(ellipse_sequence("widen", 25, seed=7))
    rig.run()
    (final,) = rig.sink.finals()
    assert final["reason"] == "max_length" and final["frame"] == 8 and final["n_processed"] == 5
    c = rig.counters_add_up()
    assert c["outside_episode"] == 15 and c["decimated"] == 5
    rig.inbox.offer("end", "long")  # its end comes later: no episode by that name is open
    rig.run()
    assert rig.pipe.counter_snapshot()["control_rejected"] == 1


def test_drain_scores_what_waits_and_closes_the_episode(model) -> None:
    rig = Rig(model)
    rig.inbox.offer("start", "cut", "heighten")
    rig.push(ellipse_sequence("heighten", 20, seed=8))
    rig.pipe.drain(5.0)   # SIGTERM path: nothing ran yet
    (final,) = rig.sink.finals()
    assert final["reason"] == "shutdown" and final["n_processed"] == 10 and final["label"] == "heighten"
    c = rig.counters_add_up()
    assert c["pending"] == 0 and c["dropped"] == 0


def test_drain_past_its_deadline_counts_the_rest_as_dropped(model) -> None:
    rig = Rig(model)
    rig.inbox.offer("start", "cut")
    rig.push(ellipse_sequence("heighten", 20, seed=8))
    rig.pipe.drain(0.0)
    c = rig.counters_add_up()
    assert c["dropped"] == 20 and c["processed"] == 0
    (final,) = rig.sink.finals()
    assert final["action"] is None and final["n_processed"] == 0


def test_event_from_a_disagreeing_clock_still_applies(model) -> None:
    """A controller whose clock runs far ahead of the camera's: its end (stamped in the
    'future') applies at the first frame that reached the daemon 0.5 s after the end did."""
    frames = ellipse_sequence("widen", 12, seed=9)
    rig = Rig(model, stride=1)
    rig.inbox.offer("start", "e")
    rig.push(frames[:6])
    rig.inbox.offer("end", "e", t_ns=10**19)
    # The end arrived 1 s ago; frames 6..8 reached us 0.1 s after it, frames 9.. 0.6 s after.
    ev = rig.inbox.events.pop()
    arrived = ev.arrival_ns - 10**9
    rig.inbox.events.append(dataclasses.replace(ev, arrival_ns=arrived))
    for i, f in enumerate(frames[6:], start=6):
        rig.counters.received += 1
        rig.ring.try_push(f, i, 1000 + i, arrived + (100 if i < 9 else 600) * 1_000_000)
    rig.run()
    assert [b["frame"] for b in rig.sink.beliefs] == list(range(9))
    (final,) = rig.sink.finals()
    assert final["reason"] == "end" and final["frame"] == 8
    assert rig.counters_add_up()["outside_episode"] == 3


class _Flaky:
    """The real model, except that it raises on frames marked with pixel (0, 0) == 1: stands
    in for a bug in the feature code, which must cost those frames, not the service."""

    def __init__(self, model) -> None:
        self._m = model

    def __getattr__(self, name: str):
        return getattr(self._m, name)

    def new_episode(self, seed=None):
        reader = self._m.new_episode(seed)
        evidence = reader.evidence

        def flaky(frames):
            if (frames[:, 0, 0] == 1).any():
                raise FloatingPointError("synthetic failure")
            return evidence(frames)

        reader.evidence = flaky
        return reader


def test_a_failing_feature_batch_is_counted_and_the_episode_goes_on(model) -> None:
    frames = ellipse_sequence("widen", 20, seed=13)
    marked = frames.copy()
    marked[4:6, 0, 0] = 1
    rig = Rig(_Flaky(model), stride=1, batch=2)
    rig.inbox.offer("start", "e")
    rig.push(marked)
    rig.inbox.offer("end", "e")
    rig.run()
    assert [b["frame"] for b in rig.sink.beliefs] == [0, 1, 2, 3] + list(range(6, 20))
    c = rig.counters_add_up()
    assert c["bad_reasons"] == {"model_error": 2} and c["processed"] == 18
    assert rig.sink.finals()[0]["n_processed"] == 18


# The daemon's clocks stood in for in a process of its own: the wall clock is made to step
# back 10 s (an NTP correction) while frames wait. The stand-ins replace ``time``'s functions
# before flexstate_service is imported, so every clock the service reads by default is one
# the script moves; the sender shares the host's wall clock, as on one machine.
_CLOCK_STEP_SCRIPT = r"""
import json, os, sys, time
sys.path[:0] = [sys.argv[1], os.path.dirname(sys.argv[1])]   # tests/service, tests
from synth import ellipse_sequence
from synthetic import SHAPE, train_tiny_flex_model, train_tiny_model
model = train_tiny_model()
frames = ellipse_sequence("widen", 60, seed=14)

wall, mono = [1_700_000_000 * 10**9], [10**12]
time.time_ns = lambda: wall[0]
time.time = lambda: wall[0] / 1e9
time.monotonic_ns = lambda: mono[0]
time.monotonic = lambda: mono[0] / 1e9

def advance(ms):
    wall[0] += int(ms * 1e6)
    mono[0] += int(ms * 1e6)

from flexstate_service.pipeline import Pipeline, PipelineConfig
from flexstate_service.ring import FrameRing
from flexstate_service.ingest import ControlInbox, Ingest, IngestCounters

class Sink:
    beliefs = []
    def belief(self, msg, packed): self.beliefs.append(msg)
    def decision(self, msg, packed): pass

ring = FrameRing(32, SHAPE)
counters = IngestCounters()
ingest = Ingest(ring, counters)
inbox, sink = ControlInbox(ingest), Sink()
pipe = Pipeline(model, ring, inbox, sink, PipelineConfig(cam="c", stride=1, seed=0))

def run():
    while pipe.run_once():
        pass

def send(lo, hi):
    for i in range(lo, hi):
        ingest.offer_frame(frames[i], i, time.time_ns())
        advance(1)
        run()

inbox.offer("start", "a", t_ns=time.time_ns())
send(0, 10)
inbox.offer("end", "a", t_ns=time.time_ns())
advance(100); run()
for i in range(10, 20):                 # no episode open; the pipeline is busy meanwhile
    ingest.offer_frame(frames[i], i, time.time_ns())
    advance(1)
wall[0] -= 10 * 10**9                   # the host's wall clock steps back 10 s
advance(100); run()
held = ring.pending()
inbox.offer("start", "b", t_ns=time.time_ns())
send(20, 60)
inbox.offer("end", "b", t_ns=time.time_ns())
advance(100); run()
print(json.dumps({"held": held, "counters": pipe.counter_snapshot(),
                  "b": [m["frame"] for m in sink.beliefs if m["episode"] == "b"],
                  "t_receive_ok": all(m["t_receive_ns"] <= m["t_publish_ns"] for m in sink.beliefs)}))
"""


def test_a_wall_clock_stepping_back_stalls_nothing() -> None:
    """Time-outs and grace windows run on the monotonic clock: frames waiting for a start when
    the wall clock steps back 10 s are let go after the grace (outside the episode), not held
    for 10 s while the ring fills and drops; the next episode gets every frame."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", _CLOCK_STEP_SCRIPT, str(Path(__file__).parent)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    c = r["counters"]
    assert r["held"] == 0, c
    assert c["dropped"] == 0 and c["pending"] == 0 and c["outside_episode"] == 10, c
    assert r["b"] == list(range(20, 60)) and c["processed"] == 50
    assert r["t_receive_ok"]
    assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                             + c["outside_episode"] + c["pending"])


def test_a_flood_of_episode_starts_is_not_a_flood_of_log_lines(model) -> None:
    """Each start (and the final decision of the episode it supersedes) logs a line at a sane
    rate, and a bounded number a second when a sender floods starts (20k starts once
    wrote 14k lines)."""
    import logging
    import math
    import time

    from flexstate_service.logs import LOGGER

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    log = logging.getLogger(LOGGER)
    log.addHandler(handler)
    old_level = log.level
    log.setLevel(logging.INFO)
    try:
        rig = Rig(model, capacity=8)
        t0 = time.monotonic()
        for i in range(3000):
            rig.inbox.offer("start", f"s{i}")
            if len(rig.inbox.events) >= 512:
                rig.run()
        rig.run()
        elapsed = time.monotonic() - t0
    finally:
        log.removeHandler(handler)
        log.setLevel(old_level)
    c = rig.counters_add_up()
    assert c["episodes"] == 3000 and c["decisions"] == 2999   # all applied, all counted
    per_kind = {name: [r for r in records if r.getMessage() == name] for name in ("episode_start", "decision")}
    allowed = 20 * (math.ceil(elapsed) + 1)
    for name, lines in per_kind.items():
        assert 0 < len(lines) <= allowed, (name, len(lines), elapsed)


def test_a_later_start_of_the_open_id_begins_it_anew_the_same_start_is_refused(model) -> None:
    frames = ellipse_sequence("widen", 30, seed=15)
    rig = Rig(model, stride=1)
    rig.inbox.offer("start", "a", t_ns=1000)
    rig.inbox.offer("start", "a", t_ns=1000)     # resent: refused
    rig.push(frames[:10])                         # captured at 1000..1009
    rig.inbox.offer("start", "a", t_ns=1010)     # the sender began anew, numbering from 0
    rig.inbox.offer("start", "a")                 # no stamp: cannot tell, refused
    rig.push(frames[10:], seq0=0, t0=1010)
    rig.inbox.offer("end", "a")
    rig.run()
    finals = rig.sink.finals()
    assert [(d["reason"], d["n_processed"], d["first_frame"]) for d in finals] == [
        ("superseded", 10, 0), ("end", 20, 0)]
    c = rig.counters_add_up()
    assert c["control_rejected"] == 2 and c["bad"] == 0 and c["episodes"] == 2
