"""The consumer side: ring -> episodes, decimation -> batched features -> filters -> messages.

One thread runs ``Pipeline.run_once`` in a loop. It walks the frames waiting in the ring in
order and, for each: applies the episode events due before it (control messages by the
sender's clock, see ``ingest.ControlEvent``; frames that arrive while no episode is open wait
``PipelineConfig.control_grace_s`` for a start still on its way), rejects a seq that
does not increase (bad), counts it outside_episode when no episode is open, decimated when
``(seq - first_seq) % stride != 0``, and otherwise copies it into the batch. A batch (at
most B frames, never spanning an episode change) goes through the episode reader's ``evidence`` (``flexstate.methods.method``)
in one call; the episode reader (paper: its ForwardFilter, O(R^2)) then steps once per frame, the
early-decision rule sees each posterior, and a belief is handed to the sink per frame.

Key-point sampling uses a generator seeded per episode, so the daemon's beliefs for an
episode equal ``model.classify_frames(strided_frames)`` (the reader is seeded per episode).

On-line learning (``learner``, flexstate_service.learner): each episode's reader records
what learning needs of it, handed to the learner when the episode ends; a model the learner
has made is taken when the next episode opens, so one model scores an episode from start to
end and beliefs and decisions carry the ``model_id`` that made them. The learner's work
happens on its own thread and process, never here.

Every frame taken from the ring lands in exactly one counter:
``received == processed + decimated + dropped + bad + outside_episode + pending``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from flexstate.methods.method import EpisodeReader, Method
from flexstate_clients import wire
from flexstate_service.ingest import CLOCK_BOUND_NS, ControlEvent, ControlInbox
from flexstate_service.logs import RateLimitedLog
from flexstate_service.ring import FrameRing

if TYPE_CHECKING:
    from flexstate_service.config import ServiceConfig

__all__ = ["Sink", "PipelineConfig", "PipelineCounters", "Episode", "Pipeline", "MotionDetector"]

_rl = RateLimitedLog()
# Episode starts and decisions: a line each at any sane rate (a 1 kHz replay of short
# sequences makes about 7 episodes a second), a bounded trickle when a sender floods starts
# (what a flood wrote before: docs/performance.md, *Small costs behind choices in the code*).
_episode_log = RateLimitedLog(burst=20, interval_s=1.0)


class Sink(Protocol):
    """Where messages go (Zenoh publishers in the daemon)."""

    def belief(self, msg: dict[str, Any], packed: bytes) -> None: ...
    def decision(self, msg: dict[str, Any], packed: bytes) -> None: ...


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """How one camera's pipeline serves it (the daemon makes it from the ServiceConfig,
    ``for_camera``; the fields' meaning is the ServiceConfig's)."""

    cam: str                         # the camera id its messages and log lines carry
    stride: int                      # process every stride-th source frame of an episode
    batch: int = 8                   # B: most frames per evidence call
    seed: int = 0                    # every episode reader is seeded with it
    episode_mode: str = "control"    # "control" | "source" | "motion"
    motion_threshold: float = 6.0    # motion mode, as in ServiceConfig
    still_threshold: float = 1.5
    still_frames: int = 20
    max_episode_frames: int = 0      # 0 = off
    # Control mode: a frame with no episode open waits this long for a start still on its
    # way, and an event with no frame waiting applies this long after it arrived.
    control_grace_s: float = 0.05

    @classmethod
    def for_camera(cls, cfg: ServiceConfig, cam: str, *, stride: int, seed: int) -> PipelineConfig:
        """``cam``'s pipeline as ``cfg`` says, with the stride and seed resolved (the model's
        unless the config sets them)."""
        return cls(cam=cam, stride=stride, batch=cfg.batch, seed=seed, episode_mode=cfg.episode_mode,
                   motion_threshold=cfg.motion_threshold, still_threshold=cfg.still_threshold,
                   still_frames=cfg.still_frames, max_episode_frames=cfg.max_episode_frames)


@dataclass
class PipelineCounters:
    """Consumer-side counts (written by the pipeline thread only)."""

    decimated: int = 0
    processed: int = 0
    published: int = 0
    outside_episode: int = 0
    episodes: int = 0
    decisions: int = 0
    bad_seq: int = 0
    bad_model: int = 0           # frames the feature code raised on (a bug, counted as bad)
    dropped_at_shutdown: int = 0
    missing: int = 0
    control_rejected: int = 0


@dataclass
class Episode:
    id: str
    label: str | None
    origin: str
    reader: EpisodeReader        # the method's online state for this episode
    first_seq: int | None = None
    n_frames: int = 0            # source frames of this episode taken from the ring, in order
    n_processed: int = 0
    last_step: Any = None
    last_seq: int | None = None
    last_t_capture_ns: int | None = None
    still_run: int = 0
    t_start_ns: int = field(default_factory=time.time_ns)
    start_t_ns: int | None = None    # the start message's t_ns (the sender's clock), if stamped

    def summary(self) -> dict[str, Any]:
        why = self.reader.unknown_reason
        return {"id": self.id, "label": self.label, "origin": self.origin, "first_frame": self.first_seq,
                "frames": self.n_frames, "n_processed": self.n_processed,
                # "unknown" with unknown_reason "novel_scene": the first frames showed a scene
                # unlike every known one, so no early decision will come
                "decision": (self.reader.decision.action if self.reader.decision is not None
                             else "unknown" if why else None),
                "unknown_reason": why}


class MotionDetector:
    """Mean absolute grey-level change between consecutive frames, on a 4x subsampled view
    (a 256x256 frame costs ~4k pixel reads, next to nothing beside the features)."""

    def __init__(self) -> None:
        self._prev: np.ndarray | None = None

    def activity(self, frame: np.ndarray) -> float:
        small = frame[::4, ::4].astype(np.int16)
        prev, self._prev = self._prev, small
        if prev is None:
            return 0.0
        return float(np.abs(small - prev).mean())


class Pipeline:
    """Parameters
    ----------
    model : the served Method; ring : FrameRing; inbox : the ControlInbox of the Ingest that
    fills ``ring`` (its counters are the producer's, for status); sink : Sink;
    config : PipelineConfig; learner : the Learner with on-line learning, else None;
    clock : the wall clock of the messages' times; monotonic : the clock of the arrival stamps.
    """

    def __init__(self, model: Method, ring: FrameRing, inbox: ControlInbox, sink: Sink, config: PipelineConfig,
                 *, learner: Any = None, clock: Callable[[], int] = time.time_ns,
                 monotonic: Callable[[], int] = time.monotonic_ns) -> None:
        if inbox.ring is not ring:
            raise ValueError("the inbox must be the ControlInbox of the ring's Ingest")
        self.model = model
        self.learner = learner
        self.swaps = 0              # models taken from the learner
        self.ring = ring
        self.inbox = inbox
        self.ingest_counters = inbox.counters
        self.sink = sink
        self.config = config
        self.cam = config.cam
        self.stride = int(config.stride)
        self.batch_size = int(config.batch)
        self.seed = config.seed
        self.episode_mode = config.episode_mode
        self.max_episode_frames = config.max_episode_frames
        self._hold_ns = int(config.control_grace_s * 1e9) if config.episode_mode == "control" else 0
        self.clock = clock          # wall clock: the messages' t_publish_ns
        self.monotonic = monotonic  # every wait and grace window (the frames' arrival stamps)
        self._grace_ns = int(config.control_grace_s * 1e9)
        self.actions = list(model.actions)
        self.model_id = model.model_id
        self.counters = PipelineCounters()
        self.episode: Episode | None = None
        self.last_seq: int | None = None      # across the stream; reset by a start
        self.motion = MotionDetector() if config.episode_mode == "motion" else None
        self._auto_n = 0
        H, W = ring.shape
        self._batch_frames = np.empty((self.batch_size, H, W), dtype=np.uint8)
        self._batch_seq = np.empty(self.batch_size, dtype=np.int64)
        self._batch_t_capture_ns = np.empty(self.batch_size, dtype=np.int64)
        self._batch_t_arrival_ns = np.empty(self.batch_size, dtype=np.int64)   # monotonic clock
        self._batch_len = 0
        self._t_first: float | None = None   # first and last batch, for the processed rate
        self._t_last: float | None = None

    def processed_per_s(self) -> float | None:
        """Processed frames per second between the first batch and the end of the last one."""
        if self._t_first is None or self._t_last is None or self._t_last <= self._t_first:
            return None
        return self.counters.processed / (self._t_last - self._t_first)

    # -- the loop body --------------------------------------------------------------------
    def run_once(self) -> int:
        """Handle what is waiting: returns the number of ring frames consumed (0 = idle)."""
        ring = self.ring
        r0 = ring.read_count
        n = ring.pending()
        consumed = released = 0
        events = self.inbox.events
        now = self.monotonic()
        while consumed < n and self._batch_len < self.batch_size:
            idx = r0 + consumed
            s = ring.slot(idx)
            tc = int(ring.t_capture_ns[s])
            while events and self._due(events[0], idx, tc, int(ring.t_arrival_ns[s])):
                ring.release(consumed - released)
                released = consumed
                self._flush()
                self._apply(events.popleft())
            if (self.episode is None and self._hold_ns
                    and self.monotonic() - int(ring.t_arrival_ns[s]) < self._hold_ns):
                # No episode open: give a start message that is still on its way (Zenoh does
                # not order it with the frames) the grace time before calling this frame
                # outside any episode. The frame waits in the ring meanwhile.
                break
            seq = int(ring.seq[s])
            frame = ring.frames[s]
            # Motion decides before the frame is taken: a start or end flushes the batch first.
            if self.motion is not None:
                change = self._motion_change(frame)
                if change is not None:
                    ring.release(consumed - released)
                    released = consumed
                    self._flush()
                    change()
            consumed += 1
            self._take(frame, seq, tc, int(ring.t_arrival_ns[s]))
            ep = self.episode
            if ep is not None and self.max_episode_frames and ep.n_frames >= self.max_episode_frames:
                ring.release(consumed - released)
                released = consumed
                self._flush()
                self._close("max_length")
        ring.release(consumed - released)
        self._flush()
        # With nothing left waiting, events apply once the frames that may precede them had
        # time to arrive (control_grace_s), or at once if they carry no time.
        if ring.pending() == 0:
            while events and (events[0].position <= r0 + consumed if events[0].t_ns is None
                              else now - events[0].arrival_ns >= self._grace_ns):
                self._apply(events.popleft())
        return consumed

    def _due(self, ev: ControlEvent, idx: int, t_capture_ns: int, t_arrival_ns: int) -> bool:
        """Does ``ev`` apply before the frame at ring index ``idx``?"""
        if ev.t_ns is None:
            return ev.position <= idx
        # The sender's clock, bounded by arrival (wire.applies_before). Frames that wait in a
        # backlog are judged by their stamps and arrivals alone, however late we are.
        return wire.applies_before(ev.t_ns, ev.arrival_ns, t_capture_ns, t_arrival_ns, CLOCK_BOUND_NS)

    def _take(self, frame: np.ndarray, seq: int, t_capture_ns: int, t_arrival_ns: int) -> None:
        c = self.counters
        if self.last_seq is not None and seq <= self.last_seq:
            c.bad_seq += 1
            _rl(logging.WARNING, "frame_rejected", "seq", seq=seq, last_seq=self.last_seq, cam=self.cam)
            return
        self.last_seq = seq
        ep = self.episode
        if ep is None:
            c.outside_episode += 1
            return
        if ep.first_seq is None:
            ep.first_seq = seq
        ep.n_frames += 1
        if (seq - ep.first_seq) % self.stride:
            c.decimated += 1
            return
        b = self._batch_len
        np.copyto(self._batch_frames[b], frame)
        self._batch_seq[b], self._batch_t_capture_ns[b], self._batch_t_arrival_ns[b] = seq, t_capture_ns, t_arrival_ns
        self._batch_len = b + 1

    def _flush(self) -> None:
        n = self._batch_len
        if n == 0:
            return
        self._batch_len = 0
        ep = self.episode
        assert ep is not None  # a batch never outlives its episode: every change flushes first
        if self._t_first is None:
            self._t_first = time.monotonic()
        c = self.counters
        try:
            evidence, missing = ep.reader.evidence(self._batch_frames[:n])
        except Exception as exc:  # noqa: BLE001 - a frame the core cannot take must not end the service
            c.bad_model += n
            _rl(logging.ERROR, "features_failed", "model_error", episode=ep.id, frames=n,
                first_seq=int(self._batch_seq[0]), error=f"{type(exc).__name__}: {exc}", cam=self.cam)
            return
        for j in range(n):
            miss = bool(missing[j])
            seq = int(self._batch_seq[j])
            step = ep.reader.step(None if miss else evidence[j], seq)
            ep.n_processed += 1
            ep.last_step, ep.last_seq, ep.last_t_capture_ns = step, seq, int(self._batch_t_capture_ns[j])
            fired = step.fired
            c.processed += 1
            c.missing += miss
            d = ep.reader.decision
            # t_receive_ns on the wire is a wall-clock time: the publish time less the time
            # the frame spent here (monotonic), so the two agree even across a clock step.
            t_pub = self.clock()
            t_rx = max(0, t_pub - (self.monotonic() - int(self._batch_t_arrival_ns[j])))
            belief = wire.belief_msg(
                cam=self.cam, episode=ep.id, frame=seq, seq=seq, t_capture_ns=int(self._batch_t_capture_ns[j]),
                t_publish_ns=t_pub, missing=miss, map_state=step.map_state,
                state_posterior=step.state_posterior, actions=self.actions,
                log_likelihood=step.log_likelihood, posterior=step.posterior,
                decision=None if d is None else {"action": d.action, "probability": d.probability, "frame": d.frame},
                t_receive_ns=t_rx, n_processed=ep.n_processed, novel=step.novel, model_id=self.model_id,
                unknown_reason=step.unknown_reason)
            self.sink.belief(belief, wire.pack(belief))
            c.published += 1
            if fired is not None:
                self._decide(ep, "early", "early", step.posterior, fired.action, fired.probability,
                             fired.frame, int(self._batch_t_capture_ns[j]))
        self._t_last = time.monotonic()

    # -- episodes -------------------------------------------------------------------------
    def _apply(self, ev: ControlEvent) -> None:
        ep = self.episode
        if ev.kind == "start":
            if ep is not None and ep.id == ev.episode:
                # The same start again (a resent message) is refused; a start of the same id
                # stamped later is the sender beginning anew (a sender that restarted, a
                # half-run example run again): the stale episode ends, superseded.
                if ev.t_ns is None or ep.start_t_ns is None or ev.t_ns <= ep.start_t_ns:
                    self._reject("duplicate_start", episode=ev.episode)
                    return
            if ep is not None:
                self._close("superseded")
            self._open(ev.episode, ev.label, ev.origin, ev.t_ns)
        else:
            if ep is None:
                self._reject("end_without_start", episode=ev.episode)
            elif ep.id != ev.episode:
                self._reject("unknown_episode", episode=ev.episode, open_episode=ep.id)
            else:
                self._close("source_end" if ev.origin == "source" else "end")

    def _reject(self, reason: str, **fields: Any) -> None:
        self.counters.control_rejected += 1
        _rl(logging.WARNING, "control_rejected", reason, **fields, cam=self.cam)

    def _open(self, episode_id: str, label: str | None, origin: str, t_ns: int | None = None) -> None:
        learner = self.learner
        if learner is None:
            reader = self.model.new_episode(self.seed)
        else:
            taken = learner.take_model()
            if taken is not None:       # between episodes: the learnt model takes over here
                self.model, self.model_id = taken
                self.actions = list(self.model.actions)
                self.swaps += 1
            reader = self.model.new_episode(self.seed, record=True)
            learner.episode_opened(episode_id)
        self.episode = Episode(id=episode_id, label=label, origin=origin, reader=reader, start_t_ns=t_ns)
        self.last_seq = None  # a publisher may restart seq at 0 for every sequence
        self.counters.episodes += 1
        _episode_log.limited(logging.INFO, "episode_start", "episode_start", episode=episode_id,
                             origin=origin, label=label, cam=self.cam)

    def _close(self, reason: str) -> None:
        """End the open episode with a final decision (flush first)."""
        self._flush()
        ep = self.episode
        if ep is None:
            return
        self.episode = None
        step = ep.last_step
        end = ep.reader.final(ep.last_seq)
        if self.learner is not None:
            self.learner.episode_closed(ep.id, ep.reader.learning_data())  # type: ignore[attr-defined]
        if step is None or end is None:
            self._decide(ep, "final", reason, None, None, None, None, None)
        else:
            # An episode unlike every training episode ends with action "unknown", reason "novel".
            final = end.decision
            self._decide(ep, "final", "novel" if final.reason == "novel" else reason, end.belief.posterior,
                         final.action, final.probability, ep.last_seq, ep.last_t_capture_ns,
                         ep.reader.unknown_reason)

    def _decide(self, ep: Episode, kind: str, reason: str, posterior: np.ndarray | None, action: str | None,
                probability: float | None, frame: int | None, t_capture_ns: int | None,
                unknown_reason: str | None = None) -> None:
        post = {} if posterior is None else dict(zip(self.actions, (float(p) for p in posterior), strict=True))
        msg = wire.decision_msg(cam=self.cam, episode=ep.id, kind=kind, action=action, probability=probability,
                                posterior=post, frame=frame, first_frame=ep.first_seq,
                                n_processed=ep.n_processed, t_capture_ns=t_capture_ns,
                                t_publish_ns=self.clock(), reason=reason, label=ep.label,
                                model_id=self.model_id, unknown_reason=unknown_reason)
        self.sink.decision(msg, wire.pack(msg))
        self.counters.decisions += 1
        _episode_log.limited(logging.INFO, "decision", "decision", episode=ep.id, kind=kind, reason=reason,
                             action=action, probability=None if probability is None else round(probability, 4),
                             frame=frame, n_processed=ep.n_processed, label=ep.label,
                             latency_ms=msg["latency_ms"], cam=self.cam)

    def _motion_change(self, frame: np.ndarray) -> Callable[[], None] | None:
        """In motion mode: the episode change this frame causes, if any (applied by the caller)."""
        activity = self.motion.activity(frame)  # type: ignore[union-attr]
        ep, cfg = self.episode, self.config
        if ep is None:
            if activity >= cfg.motion_threshold:
                self._auto_n += 1
                name = f"motion-{self._auto_n}"
                return lambda: self._open(name, None, "motion")
            return None
        if ep.origin != "motion":
            return None
        ep.still_run = ep.still_run + 1 if activity < cfg.still_threshold else 0
        if ep.still_run >= cfg.still_frames:
            return lambda: self._close("stillness")
        return None

    # -- shutdown and status --------------------------------------------------------------
    def drain(self, deadline_s: float) -> None:
        """Finish: score what is waiting until the deadline, count the rest as dropped,
        apply pending events, and end an open episode (final decision, reason shutdown)."""
        t_end = time.monotonic() + deadline_s
        while self.ring.pending() and time.monotonic() < t_end:
            self.run_once()
        left = self.ring.pending()
        if left:
            self.ring.release(left)
            self.counters.dropped_at_shutdown += left
        while self.inbox.events:
            self._apply(self.inbox.events.popleft())
        self._close("shutdown")

    def counter_snapshot(self) -> dict[str, Any]:
        """The status counters. Read from another thread while frames flow: the consumer's
        counts first, then the producer's, ``received`` last, so a frame in flight shows in
        ``pending`` (never negative) rather than twice or nowhere."""
        c, ic = self.counters, self.ingest_counters
        snap: dict[str, Any] = {
            "decimated": c.decimated, "processed": c.processed, "published": c.published,
            "outside_episode": c.outside_episode, "episodes": c.episodes, "decisions": c.decisions,
            "missing": c.missing,
        }
        bad_seq, bad_model, dropped_late = c.bad_seq, c.bad_model, c.dropped_at_shutdown
        bad_reasons = dict(ic.bad)
        if bad_seq:
            bad_reasons["seq"] = bad_seq
        if bad_model:
            bad_reasons["model_error"] = bad_model
        dropped = self.ring.dropped + dropped_late
        control_rejected = ic.control_rejected + c.control_rejected
        received = ic.received
        bad = sum(bad_reasons.values())
        snap.update(received=received, dropped=dropped, bad=bad, bad_reasons=bad_reasons,
                    control_rejected=control_rejected, seq_gaps=ic.seq_gaps)
        snap["pending"] = received - (snap["processed"] + snap["decimated"] + snap["outside_episode"]
                                      + dropped + bad)
        return snap
