"""``flexstate replay DATA``: the load test. Plays recorded frames to a daemon over Zenoh.

Each sequence of the dataset becomes one episode: an ``episode`` ``start`` message (unique
episode id, the sequence's action as ``label``), its frames on ``<prefix>/<cam>/frames`` at
``--rate`` x ``--speed`` frames a second, an ``end`` message, and straight on to the next
sequence (the only gap is decoding it). Zenoh does not keep the order between the frames
and episode keys; the daemon orders them by the sender's clock, so frames (``t_capture_ns``)
and episode messages (``t_ns``) are stamped with this process's ``time.time_ns()``. After
the last sequence the client waits (up to ``--settle``) for every final decision and for the
daemon's counters. Meanwhile it listens to beliefs and decisions, and it asks the daemon's
``status`` before and after so the report can account for every frame: ``sent = processed +
decimated + dropped + rejected`` where ``rejected`` = the daemon's ``bad`` +
``outside_episode`` counters (deltas over the run; another source feeding the same daemon
meanwhile would show up in them too).

Frames: payload = the H*W grey pixels, attachment = ``wire.frame_meta(seq, t_capture_ns,
H, W)``. ``seq`` counts source frames over the whole run (0, 1, 2, ... across episodes and
loops), like a camera's counter that never restarts, so a daemon that rejects duplicate or
out-of-order numbers sees none. ``t_capture_ns`` is ``time.time_ns()`` when the frame is
sent: the replay plays the camera.

Pacing: an absolute schedule (frame i is due at t0 + i/rate, so errors do not accumulate);
the client sleeps until the deadline (``time.sleep`` overshoots a little; the schedule is
absolute, so that costs no rate) and, with ``--spin-us``, sleeps only until that long before
it and spins on the clock for the rest: tighter timing for a core's worth of spinning, taken
from the daemon on a small machine (docs/performance.md, *Session 2: the daemon's per-frame
path*). The achieved rate and the lateness of the frames are measured and reported.

Latency: ``latency_ms`` is capture -> belief received by this client (end to end, same
host clock); ``daemon_latency_ms`` is capture -> belief published, from the belief's own
``t_publish_ns``. Across hosts only the second is meaningful unless the clocks are synced.

The report (rows, totals, table, ``--check``) is built in :mod:`.replay_report` from what
this loop sent and collected; its names are re-exported here.

OpenCV (to read videos) is imported only inside :func:`run`, through ``flexstate.io.data``.
"""

from __future__ import annotations

import argparse
import array
import collections
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flexstate.errors import FlexstateError

from . import wire
from ._session import (
    NoAnswerError,
    add_client_arguments,
    client_config,
    describe_endpoints,
    encoding,
    keys_from_args,
    open_session,
    query_one,
    wait_matching,
)
from ._view import Style, format_decision
from .replay_report import (
    EpisodeRecord,
    IntervalHistogram,
    Received,
    build_report,
    check_report,
    latency_histogram,
    percentiles,
    report_table,
)

__all__ = [
    "HELP",
    "EXIT_NO_DAEMON",
    "add_arguments",
    "run",
    "ReplaySequence",
    "ReplayOptions",
    "Pacer",
    "replay",
    "find_sequences",
    "report_table",
    "check_report",
    "percentiles",
    "latency_histogram",
    "IntervalHistogram",
]

HELP = "replay a dataset's frames to a daemon over Zenoh and report rate, latency and decisions"

EXIT_NO_DAEMON = 3
# Decoded sequences are kept for --loop while they fit in this many bytes.
_CACHE_BYTES = 1 << 30
# The counters whose deltas must add up to the frames the daemon received.
_OUTCOMES = ("processed", "decimated", "dropped", "bad", "outside_episode")


@dataclass(frozen=True)
class ReplaySequence:
    """One sequence to replay: where its frames are and its ground-truth action (or None)."""

    path: str
    label: str | None
    name: str


@dataclass(frozen=True, kw_only=True)
class ReplayOptions:
    rate: float = 1000.0          # frames a second; 0 = as fast as possible
    speed: float = 1.0            # multiplies rate
    loop: int = 1                 # passes over the dataset
    settle: float = 3.0           # seconds to wait for a final decision / the counters
    spin_us: float = 0.0          # spin this long before each deadline instead of sleeping
    connect_timeout: float = 10.0  # seconds to wait for the daemon at the start
    where: str = ""               # endpoints, for error messages
    feedback: bool = False        # send each sequence's label as its outcome after its end

    def __post_init__(self) -> None:
        if not self.rate >= 0:
            raise FlexstateError(f"--rate={self.rate}: must be >= 0 (0 = as fast as possible)")
        if not self.speed > 0:
            raise FlexstateError(f"--speed={self.speed}: must be > 0")
        if self.loop < 1:
            raise FlexstateError(f"--loop={self.loop}: must be >= 1")
        if not self.spin_us >= 0:
            raise FlexstateError(f"--spin-us={self.spin_us}: must be >= 0")
        if not self.settle > 0 or not self.connect_timeout > 0:
            raise FlexstateError("--settle and --connect-timeout must be > 0")

    @property
    def effective_rate(self) -> float:
        return self.rate * self.speed


class Pacer:
    """Hands out send times on an absolute schedule at ``rate`` Hz (0: no pacing).

    Sleeps until ``spin_ns`` before each deadline, then spins on ``perf_counter_ns``:
    ``time.sleep`` alone overshoots a little, a pure spin burns a core. A frame
    more than ``max_behind`` periods late re-anchors the schedule instead of bursting.
    """

    def __init__(self, rate: float, spin_ns: int = 0, max_behind: int = 20) -> None:
        self.period_ns = int(round(1e9 / rate)) if rate > 0 else 0
        self.spin_ns = spin_ns
        self.max_behind = max_behind
        self.t0 = 0
        self.i = 0
        self.late_ns: list[int] = []

    def start(self) -> None:
        self.t0 = time.perf_counter_ns()
        self.i = 0

    def wait(self) -> int:
        """Block until the next frame is due; return perf_counter_ns at release."""
        if not self.period_ns:
            self.i += 1
            return time.perf_counter_ns()
        deadline = self.t0 + self.i * self.period_ns
        now = time.perf_counter_ns()
        if deadline - now > self.spin_ns:
            time.sleep((deadline - now - self.spin_ns) / 1e9)
        while (now := time.perf_counter_ns()) < deadline:
            pass
        late = now - deadline
        self.late_ns.append(late)
        if late > self.max_behind * self.period_ns:
            self.t0, self.i = now, 0  # a long stall: restart the schedule, do not burst
        self.i += 1
        return now


def find_sequences(data: str | os.PathLike[str], label: str | None = None) -> list[ReplaySequence]:
    """The sequences under ``data``: a dataset root (``DATA/<action>/<sequence>``), a single
    video file or frame folder, or a flat folder of them (``DATA/<sequence>``); the label of
    the last two from ``label`` (None: unlabelled)."""
    from flexstate.io.data import find_dataset, is_sequence  # OpenCV: only when replaying

    root = Path(data)
    if not root.exists():
        raise FlexstateError(f"{root}: no such file or directory")
    # data.is_sequence, the one rule: a folder with sequences inside is a dataset or a folder
    # of videos even if images lie beside them (the dev set's preview.png).
    if is_sequence(root):
        return [ReplaySequence(str(root), label, root.stem)]
    if root.is_file():
        raise FlexstateError(f"{root}: not a video (.avi, .mp4, .mkv), a frame folder or a dataset")
    inside = sorted(p for p in root.iterdir() if not p.name.startswith("."))
    flat = [p for p in inside if is_sequence(p)]
    if flat and len(flat) == len([p for p in inside if p.is_dir() or is_sequence(p)]):
        # Only sequences here, no action folders: a flat folder of videos (or frame folders).
        return [ReplaySequence(str(p), label, p.stem) for p in flat]
    ds = find_dataset(root, min_actions=1)
    return [ReplaySequence(str(s.path), s.action if label is None else label, f"{s.action}/{s.name}")
            for s in ds.sequences]


class _Inbox:
    """What arrives from the daemon while replaying; filled from Zenoh's threads.

    Beliefs are checked and reduced on arrival to what the report needs (a count per episode
    and two latencies, 16 bytes a belief), so a long run does not hold every message;
    decisions are kept whole, they are few and shown live.
    """

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.lock = threading.Lock()
        self.beliefs_per_episode: collections.Counter[str] = collections.Counter()
        self.n_beliefs = 0            # ours, i.e. of this run's episodes
        self.other_beliefs = 0        # of other episodes (another client, an earlier run)
        self.e2e_ms = array.array("d")        # capture -> belief received here
        self.at_daemon_ms = array.array("d")  # capture -> belief published by the daemon
        self.decisions: list[dict[str, Any]] = []
        self.seen: set[tuple[str, str]] = set()   # (episode, kind) of the decisions kept
        self.new_decisions: collections.deque[dict[str, Any]] = collections.deque()
        self.undecodable = 0
        self.changed = threading.Condition(self.lock)

    def on_belief(self, sample: Any) -> None:
        t_recv = time.time_ns()
        try:
            msg = wire.check_belief(sample.payload.to_bytes())
        except wire.WireError:
            with self.lock:
                self.undecodable += 1
            return
        ep = msg["episode"]
        with self.lock:
            if not ep.startswith(self.run_id):
                self.other_beliefs += 1
                return
            self.beliefs_per_episode[ep] += 1
            self.n_beliefs += 1
            self.e2e_ms.append((t_recv - msg["t_capture_ns"]) / 1e6)
            self.at_daemon_ms.append((msg["t_publish_ns"] - msg["t_capture_ns"]) / 1e6)

    def on_decision(self, sample: Any) -> None:
        try:
            msg = wire.check_decision(sample.payload.to_bytes())
        except wire.WireError:
            with self.lock:
                self.undecodable += 1
            return
        with self.changed:
            # Recovery and the queryable fallback may bring a decision twice. A set, not a
            # scan of the list (docs/performance.md, *Small costs behind choices in the code*).
            ident = (msg["episode"], msg["kind"])
            if ident in self.seen:
                return
            self.seen.add(ident)
            self.decisions.append(msg)
            self.new_decisions.append(msg)
            self.changed.notify_all()

    def received(self) -> Received:
        """A copy of what arrived so far, for the report."""
        with self.lock:
            return Received(dict(self.beliefs_per_episode), self.e2e_ms.tolist(), self.at_daemon_ms.tolist(),
                            self.n_beliefs, self.other_beliefs, self.undecodable, list(self.decisions))

    def wait_decision(self, episode: str, kind: str, timeout: float,
                      show: Callable[[], None]) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            show()
            with self.changed:
                if (episode, kind) in self.seen:
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.changed.wait(min(remaining, 0.05))


def _counters(status: dict[str, Any]) -> dict[str, int]:
    c = status.get("counters")
    if not isinstance(c, dict):
        raise FlexstateError("status: the daemon's answer has no 'counters' map")
    return {k: int(v) for k, v in c.items() if isinstance(v, int)}


class _Camera:
    """One camera's side of a run: its publishers and subscribers, what came back from its
    daemon, and the daemon's counters before the run."""

    def __init__(self, session: Any, keys: wire.Keys, run_id: str, feedback: bool) -> None:
        import zenoh
        from zenoh import ext

        self.keys = keys
        self.inbox = _Inbox(run_id)
        self.sent = 0
        self.outcomes_sent = 0
        self.status_before: dict[str, Any] = {}
        self.before: dict[str, int] = {}
        self.delta: dict[str, int] = {}
        # Decisions travel with congestion control DROP: an advanced subscriber with recovery
        # gets a lost one again from the daemon's cache. Beliefs are only counted: a lost
        # belief shows as beliefs_received < processed.
        self.subs = [session.declare_subscriber(keys.belief, self.inbox.on_belief),
                     ext.declare_advanced_subscriber(session, keys.decision, self.inbox.on_decision,
                                                     recovery=ext.RecoveryConfig(heartbeat=True))]
        # BLOCK: a frame is never dropped on the way; if the daemon cannot take them, the
        # achieved rate shows it. Frames and episode messages travel on different keys, whose
        # relative order Zenoh does not keep: the daemon orders them by the sender's clock, so
        # both are stamped with this process's time.time_ns().
        self.frames_pub = session.declare_publisher(
            keys.frames, encoding=encoding(wire.SCHEMA_FRAME, "application/octet-stream"),
            congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.episode_pub = session.declare_publisher(
            keys.episode, encoding=encoding(wire.SCHEMA_EPISODE),
            congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        # --feedback: the robot controller's part, the outcome of each sequence after its end.
        self.outcome_pub = session.declare_publisher(
            keys.outcome, encoding=encoding(wire.SCHEMA_OUTCOME),
            congestion_control=zenoh.CongestionControl.BLOCK) if feedback else None

    def undeclare(self) -> None:
        for entity in [*self.subs, self.frames_pub, self.episode_pub, self.outcome_pub]:
            if entity is not None:
                entity.undeclare()

    def delta_of(self, st: dict[str, Any]) -> dict[str, int]:
        after = _counters(st)
        return {k: after.get(k, 0) - self.before.get(k, 0) for k in set(after) | set(self.before)}


def replay(session: Any, keys: wire.Keys | Sequence[wire.Keys], sequences: Sequence[ReplaySequence],
           opts: ReplayOptions, *, load: Callable[[str], Any],
           on_decision: Callable[[dict[str, Any]], None] | None = None,
           log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Replay ``sequences`` through ``session``; return the report (a JSON-able dict).

    ``keys``: one camera's keys, or several: every sequence then goes to each camera at once
    (the same frames, one schedule at ``opts.rate``, an episode per camera), and the report
    has a row per camera and sequence and totals per camera and overall.
    ``load(path)`` returns the frames of one sequence as a (T, H, W) uint8 array.
    """
    import numpy as np
    import zenoh

    log = log or (lambda _msg: None)
    run_id = f"replay-{os.getpid():x}{os.urandom(3).hex()}"
    all_keys = [keys] if isinstance(keys, wire.Keys) else list(keys)
    if not all_keys or len({k.cam for k in all_keys}) != len(all_keys):
        raise FlexstateError(f"cameras {[k.cam for k in all_keys]}: give each camera once")
    cams: list[_Camera] = []

    def show() -> None:
        for cam in cams:
            while cam.inbox.new_decisions:
                msg = cam.inbox.new_decisions.popleft()
                if on_decision is not None and str(msg.get("episode", "")).startswith(run_id):
                    on_decision(msg)

    def status(cam: _Camera) -> dict[str, Any]:
        return query_one(session, cam.keys.status, opts.connect_timeout, wire.SCHEMA_STATUS, opts.where)

    def wait_status(cam: _Camera, pred: Callable[[dict[str, int]], bool], timeout: float,
                    what: str) -> dict[str, int]:
        deadline = time.monotonic() + timeout
        while True:
            delta = cam.delta_of(status(cam))
            if pred(delta):
                return delta
            if time.monotonic() >= deadline:
                log(f"{cam.keys.cam}: {what}: not seen within {timeout:g} s; going on")
                return delta
            show()
            time.sleep(0.002)

    def finished(delta: dict[str, int]) -> int:
        return sum(delta.get(k, 0) for k in _OUTCOMES)

    records: list[EpisodeRecord] = []
    intervals = IntervalHistogram()     # between consecutive frames of a sequence
    interrupted = False
    try:
        for k in all_keys:
            cams.append(_Camera(session, k, run_id, opts.feedback))
        for cam in cams:
            wait_matching(cam.frames_pub, opts.connect_timeout,
                          f"no daemon listens for frames (looked at {opts.where or 'the endpoints'})")
            wait_matching(cam.episode_pub, opts.connect_timeout, "the daemon takes no episode messages")
            cam.status_before = status(cam)
            cam.before = _counters(cam.status_before)

        cache: dict[str, Any] = {}
        cached_bytes = 0
        next_seq = 0
        send_ns = 0
        old_switch = sys.getswitchinterval()
        # Ctrl-C while sending: the open episode is ended where it was cut and the report
        # covers what was sent (a second Ctrl-C during the settle quits without one).
        open_episode: str | None = None
        try:
            for n_pass in range(opts.loop):
                for index, sequence in enumerate(sequences):
                    frames = cache.get(sequence.path)
                    if frames is None:
                        frames = np.ascontiguousarray(load(sequence.path))
                        if frames.ndim != 3 or frames.dtype != np.uint8 or not len(frames):
                            raise FlexstateError(f"{sequence.path}: expected grey uint8 frames "
                                                 f"(T, H, W), got {frames.dtype} {frames.shape}")
                        if opts.loop > 1 and cached_bytes + frames.nbytes <= _CACHE_BYTES:
                            cache[sequence.path] = frames
                            cached_bytes += frames.nbytes
                    payloads = [f.tobytes() for f in frames]
                    h, w = (int(x) for x in frames.shape[1:])
                    # Ids that sort as the dataset does (0, 1, ..., 10, not 0, 1, 10, 11); the
                    # start also tells the sequence's own name (a recorder names its video by it).
                    # Every camera gets the same id: the same sequence, one episode per camera.
                    episode = (f"{run_id}-{n_pass:0{len(str(opts.loop - 1))}d}-"
                               f"{index:0{len(str(len(sequences) - 1))}d}")
                    open_episode = episode
                    for cam in cams:
                        records.append(EpisodeRecord(sequence, episode, len(payloads), next_seq, (h, w),
                                                     cam=cam.keys.cam))
                        cam.episode_pub.put(wire.episode_msg("start", episode, time.time_ns(),
                                                             sequence.label, sequence.name.rsplit("/", 1)[-1]))
                    frame_pubs = [cam.frames_pub for cam in cams]
                    pacer = Pacer(opts.effective_rate, spin_ns=int(opts.spin_us * 1000))
                    first = last = 0
                    # A short switch interval lets the belief callbacks take the GIL from the
                    # pacer (when it spins) within 0.2 ms, so their arrival stamps stay honest.
                    sys.setswitchinterval(2e-4)
                    try:
                        pacer.start()
                        for payload in payloads:
                            released = pacer.wait()
                            # Each camera's frame stamped as it goes out: the capture of that camera.
                            for pub in frame_pubs:
                                pub.put(payload, attachment=wire.frame_meta(next_seq, time.time_ns(), h, w))
                            next_seq += 1
                            if last:
                                intervals.add(released - last)
                            else:
                                first = released
                            last = released
                            if any(cam.inbox.new_decisions for cam in cams):
                                show()
                        send_ns += last - first
                    finally:
                        sys.setswitchinterval(old_switch)
                    for cam in cams:
                        cam.episode_pub.put(wire.episode_msg("end", episode, time.time_ns(), sequence.label))
                        if cam.outcome_pub is not None and sequence.label is not None:
                            cam.outcome_pub.put(wire.outcome_msg(episode, sequence.label, time.time_ns()))
                            cam.outcomes_sent += 1
                    open_episode = None
                    show()
        except KeyboardInterrupt:
            interrupted = True
            log("interrupted: ending the open episode and reporting what was sent "
                "(Ctrl-C again to quit without the report)")
            for rec in records:
                if rec.episode == open_episode:
                    rec.frames = next_seq - rec.first_seq
            if open_episode is not None:
                for cam in cams:
                    cam.episode_pub.put(wire.episode_msg("end", open_episode, time.time_ns()))
        for cam in cams:
            cam.sent = next_seq     # every camera got every frame
        # The daemon applies an end once it knows no earlier frame is still on the way, so
        # the final decisions come a little after the last frame.
        by_cam = {cam.keys.cam: cam for cam in cams}
        missing = [rec for rec in records
                   if not by_cam[rec.cam].inbox.wait_decision(rec.episode, "final", opts.settle, show)]
        for cam in cams:
            lost = [rec for rec in missing if rec.cam == cam.keys.cam]
            if not lost:
                continue
            # Last resort: the daemon's decision queryable keeps the recent ones.
            for reply in session.get(cam.keys.decision, consolidation=zenoh.ConsolidationMode.NONE,
                                     timeout=opts.settle):
                if reply.ok is not None:
                    cam.inbox.on_decision(reply.ok)
            for rec in lost:
                if not cam.inbox.wait_decision(rec.episode, "final", 0.0, show):
                    where = f" on {cam.keys.cam}" if len(cams) > 1 else ""
                    log(f"no final decision for {rec.episode}{where} ({rec.seq.path}) "
                        f"within {opts.settle:g} s")
        for cam in cams:
            # Let the daemon finish: its counters must cover every frame sent.
            cam.delta = wait_status(
                cam, lambda d, n=cam.sent: d.get("received", 0) >= n and finished(d) >= n,
                opts.settle, "the daemon's counters for every frame sent")
        # Beliefs of the last frames may still be on the way.
        deadline = time.monotonic() + 1.0
        while (any(cam.inbox.n_beliefs < cam.delta.get("processed", 0) for cam in cams)
               and time.monotonic() < deadline):
            time.sleep(0.01)
        show()
    finally:
        for cam in cams:
            cam.undeclare()

    report = build_report(records, {cam.keys.cam: cam.inbox.received() for cam in cams}, run_id=run_id,
                          sent={cam.keys.cam: cam.sent for cam in cams}, send_s=send_ns / 1e9,
                          delta={cam.keys.cam: cam.delta for cam in cams},
                          status={cam.keys.cam: cam.status_before for cam in cams},
                          target_hz=opts.effective_rate, intervals=intervals)
    report["interrupted"] = interrupted
    if opts.feedback:
        learning = {cam.keys.cam: _learning_delta(cam.status_before, lambda c=cam: status(c),
                                                  cam.outcomes_sent, opts.settle, log)
                    for cam in cams}
        for cam in cams:
            report["cams"][cam.keys.cam]["outcomes_sent"] = cam.outcomes_sent
            report["cams"][cam.keys.cam]["learning"] = learning[cam.keys.cam]
        report["outcomes_sent"] = sum(cam.outcomes_sent for cam in cams)
        report["learning"] = _learning_total(list(learning.values()))
    return report


def _learning_total(per_cam: list[dict[str, Any]]) -> dict[str, Any]:
    """The learning of every camera together (one camera: its own)."""
    if len(per_cam) == 1:
        return per_cam[0]
    enabled = [x for x in per_cam if x.get("enabled")]
    if not enabled:
        return {"enabled": False}
    reasons: collections.Counter[str] = collections.Counter()
    for x in enabled:
        reasons.update(x["rejected_reasons"])
    models = {x["model_id"] for x in enabled}
    return {"enabled": True, **{k: sum(x[k] for x in enabled) for k in ("learnt", "rejected", "refits")},
            "rejected_reasons": dict(reasons), "model_id": models.pop() if len(models) == 1 else None}


def _learning_delta(before: dict[str, Any], status: Callable[[], dict[str, Any]], sent: int,
                    settle: float, log: Callable[[str], None]) -> dict[str, Any]:
    """What the daemon did with the outcomes sent: learnt and rejected over the run (waits up to
    ``settle`` for every outcome to be learnt or rejected), and its model now."""
    b = before.get("learning") or {}
    if not b.get("enabled"):
        log("--feedback: the daemon does not learn (start it with `serve --learn`); outcomes ignored")
        return {"enabled": False}
    deadline = time.monotonic() + settle
    while True:
        a = status().get("learning") or {}
        learnt = int(a.get("learnt", 0)) - int(b.get("learnt", 0))
        rejected = int(a.get("rejected", 0)) - int(b.get("rejected", 0))
        if learnt + rejected >= sent or time.monotonic() >= deadline:
            break
        time.sleep(0.02)
    reasons = {k: int(v) - int((b.get("rejected_reasons") or {}).get(k, 0))
               for k, v in (a.get("rejected_reasons") or {}).items()}
    return {"enabled": True, "learnt": learnt, "rejected": rejected,
            "rejected_reasons": {k: v for k, v in reasons.items() if v},
            "model_id": a.get("learnt_model_id"), "refits": int(a.get("refits", 0)) - int(b.get("refits", 0)),
            "training_episodes": a.get("training_episodes"), "online_episodes": a.get("online_episodes")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", metavar="DATA",
                        help="dataset folder (DATA/<action>/<sequence>), or one video / frame folder")
    parser.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                        help="frames a second (default: 1000; 0 = as fast as possible)")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="multiply the rate by X (default: 1)")
    parser.add_argument("--loop", type=int, default=1, metavar="N",
                        help="replay the dataset N times (default: 1)")
    parser.add_argument("--label", default=None,
                        help="the ground-truth action of a single sequence (or override all)")
    parser.add_argument("--report", default=None, metavar="FILE",
                        help="write the report as JSON to FILE")
    parser.add_argument("--json", action="store_true",
                        help="print the report as JSON instead of the table")
    parser.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                        help="spin on the clock this long before each frame's deadline instead of "
                             "sleeping: tighter timing for CPU (default 0: sleep; time.sleep "
                             "overshoots ~0.1 ms)")
    parser.add_argument("--settle", type=float, default=3.0, metavar="S",
                        help="seconds to wait for each final decision and the counters (default: 3)")
    parser.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to wait for the daemon to answer (default: 10)")
    parser.add_argument("--quiet", action="store_true", help="do not show decisions live")
    parser.add_argument("--feedback", action="store_true",
                        help="after each sequence's end, send its label (its folder name) as the outcome on "
                             "<prefix>/<cam>/outcome, as a robot controller would (for `serve --learn`)")
    parser.add_argument("--check", action="store_true",
                        help="exit 1 unless every frame is accounted for, every sequence got a "
                             "final decision and every processed frame a belief")
    parser.add_argument("--cams", default=None, metavar="CAM,CAM,...",
                        help="send every sequence to each of these cameras at once, each at --rate "
                             "(instead of --cam); the report has a row per camera and sequence")
    add_client_arguments(parser)


def _camera_keys(args: argparse.Namespace) -> list[wire.Keys]:
    """The cameras to send to: ``--cams`` (comma-separated, each once) or ``--cam``."""
    if args.cams is None:
        return [keys_from_args(args)]
    if args.cam != wire.DEFAULT_CAM:
        raise FlexstateError("--cam and --cams: give one of them")
    names = [c.strip() for c in args.cams.split(",")]
    if not all(names) or len(set(names)) != len(names):
        raise FlexstateError(f"--cams={args.cams}: camera ids separated by commas, each once")
    try:
        return [wire.Keys(args.prefix, c) for c in names]
    except wire.WireError as exc:
        raise FlexstateError(f"--cams: {exc}") from None


def _check_role(args: argparse.Namespace) -> None:
    """FlexstateError when the session's certificate is a role the secured router's rules do
    not let do a replay's part (send frames and episodes, read beliefs, decisions and status):
    through the router it would only find "no daemon listens" after its timeout."""
    from flexstate_service.security import role_lacks

    conf = client_config(args)
    needs = [("publish", "frames"), ("publish", "episode"), ("subscribe", "belief"),
             ("subscribe", "decision"), ("get", "status")] + ([("publish", "outcome")] if args.feedback else [])
    for use, what in needs:
        lack = role_lacks(conf, args.prefix, use, what)
        if lack:
            where = f"--zenoh-config {args.zenoh_config}: " if args.zenoh_config else ""
            raise FlexstateError(f"{where}{lack}; `flexstate replay` runs with the deployment's replay.json5")


def run(args: argparse.Namespace) -> int:

    from flexstate.io.data import read_frames  # OpenCV comes in here, never at import

    opts = ReplayOptions(rate=args.rate, speed=args.speed, loop=args.loop, settle=args.settle,
                         spin_us=args.spin_us, feedback=args.feedback,
                         connect_timeout=args.connect_timeout, where=describe_endpoints(args))
    keys = _camera_keys(args)
    _check_role(args)
    if args.label is not None:
        try:
            wire.check_label(args.label)
        except wire.WireError as exc:
            raise FlexstateError(f"--label: {exc}") from None
    sequences = find_sequences(args.data, args.label)
    if not sequences:
        raise FlexstateError(f"{args.data}: no sequences to replay")
    style = Style.for_stream(sys.stderr)

    def on_decision(msg: dict[str, Any]) -> None:
        if not args.quiet:
            print(format_decision(msg, style), file=sys.stderr, flush=True)

    def log(text: str) -> None:
        print(f"flexstate replay: {text}", file=sys.stderr, flush=True)

    try:
        with open_session(args, timeout=opts.connect_timeout) as session:
            report = replay(session, keys, sequences, opts, load=read_frames,
                            on_decision=on_decision, log=log)
    except NoAnswerError as exc:
        print(f"flexstate replay: error: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2) if args.json else report_table(report))
    if report["interrupted"]:
        log(f"interrupted after {report['sent']} frames of {len(report['sequences'])} episode(s)"
            + (f"; the partial report is in {args.report}" if args.report else ""))
        return 130
    if args.check:
        problems = check_report(report)
        for p in problems:
            log(f"check failed: {p}")
        return 1 if problems else 0
    return 0
