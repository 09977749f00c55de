"""``flexstate record``: a Zenoh frame stream to a labelled dataset on disk.

Subscribes to ``<prefix>/<cam>/frames`` and ``<prefix>/<cam>/episode`` -- what the daemon
reads -- and writes every episode as one lossless video, ``DIR/<label>/<episode>.avi``
(FFV1: the frames read back bit-identical), the layout ``flexstate train``, ``evaluate`` and
``replay`` take. ``DIR/recording.json`` lists what was recorded, with the frame numbers,
the holes in the sender's numbering (frames lost on the way) and the counters.

Episodes and frames travel on different keys and Zenoh does not order across keys, so, like
the daemon, the recorder orders them by the sender's clock: a frame belongs to the episode
whose ``start`` came at or before its ``t_capture_ns`` and whose ``end`` came after it. A
frame is placed once it has waited ``--grace`` seconds (time for a late episode message to
arrive); an episode is finished once its ``end`` has waited twice that. A video is written
under a hidden ``.part`` name and renamed when its episode is finished, so the folder only
ever shows whole episodes; an episode still open when the recorder stops is deleted unless
``--keep-incomplete``.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.errors import FlexstateError

from . import wire
from ._session import NoAnswerError, add_client_arguments, keys_from_args, open_session

__all__ = ["HELP", "add_arguments", "run", "Recorder"]

HELP = "record a Zenoh frame stream into a labelled dataset (one lossless video per episode)"

GRACE_S = 0.5
FPS_PROBE = 32          # frames buffered to measure an episode's frame rate before writing
CHANNEL_CAPACITY = 8192  # frames Zenoh holds for the recorder; beyond, the oldest are lost (seq gaps)
MANIFEST = "recording.json"


def _safe(name: str) -> str:
    """A file or folder name: letters, digits, '.', '_', '-'; never hidden, never empty."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).lstrip(".") or "_"


@dataclass
class _Episode:
    id: str
    label: str | None
    t_start: int
    t_end: int | None = None
    end_arrival: float | None = None
    ended_by: str = "end"
    frames: list[np.ndarray] = field(default_factory=list)   # the rate probe, before writing
    t_captures: list[int] = field(default_factory=list)
    first_seq: int | None = None
    last_seq: int | None = None
    seq_gaps: int = 0
    n_frames: int = 0
    t_first: int | None = None
    t_last: int | None = None
    fps: float | None = None
    writer: Any = None
    path: Path | None = None


class Recorder:
    """The recorder's logic without Zenoh: feed it episode messages and frames with their
    arrival time (``now``, monotonic seconds), call ``poll(now)``; videos go under ``root``.

    Counters: ``received`` frames, ``recorded`` (written to a kept video), ``bad`` (with
    ``bad_reasons``), ``outside_episode`` (in no episode's window, or after their episode was
    finished), ``control_rejected``, ``discarded`` (frames of episodes not kept)."""

    def __init__(self, root: str | Path, *, grace_s: float = GRACE_S, fps: float | None = None,
                 unlabelled: str = "unlabelled", keep_incomplete: bool = False,
                 source: dict[str, Any] | None = None, say: Any = None) -> None:
        self.root = Path(root)
        self.grace_s = float(grace_s)
        self.fps = fps
        self.unlabelled = unlabelled
        self.keep_incomplete = keep_incomplete
        self.source = dict(source or {})
        self.say = say or (lambda text: None)
        self.episodes: list[_Episode] = []            # not finished yet, in start order
        self.held: deque[tuple[float, int, int, np.ndarray]] = deque()  # (arrival, seq, t, frame)
        self.kept: list[dict[str, Any]] = []
        self.counters: dict[str, Any] = {"received": 0, "recorded": 0, "bad": 0, "bad_reasons": {},
                                         "outside_episode": 0, "control_rejected": 0, "discarded": 0}
        self.t_latest = 0          # newest capture time seen: the time of an episode message without one
        self.t_finished = -1       # capture times up to here belong to finished episodes
        self.t_started = time.time_ns()

    # -- input -------------------------------------------------------------------------
    def on_episode(self, payload: bytes, now: float) -> bool:
        try:
            msg = wire.check_episode_msg(payload)
        except wire.WireError as exc:
            return self._reject_control(str(exc))
        t = msg.get("t_ns")
        t = t if isinstance(t, int) and not isinstance(t, bool) else self.t_latest + 1
        open_ep = self.episodes[-1] if self.episodes and self.episodes[-1].t_end is None else None
        if msg["kind"] == "start":
            if t < self.t_finished or any(e.t_start >= t for e in self.episodes):
                return self._reject_control(f"start of {msg['episode']!r} is not after the last episode")
            if open_ep is not None and open_ep.id == msg["episode"]:
                return self._reject_control(f"a second start of {msg['episode']!r}")
            if open_ep is not None:   # a start ends the open episode, as in the daemon
                open_ep.t_end, open_ep.end_arrival, open_ep.ended_by = t, now, "superseded"
            self.episodes.append(_Episode(msg["episode"], msg.get("label"), t))
            return True
        if open_ep is None or open_ep.id != msg["episode"] or t < open_ep.t_start:
            return self._reject_control(f"end of {msg['episode']!r} matches no open episode")
        open_ep.t_end, open_ep.end_arrival = t, now
        return True

    def on_frame(self, payload: bytes, attachment: bytes | None, now: float) -> bool:
        self.counters["received"] += 1
        try:
            meta = wire.check_frame_meta(attachment, len(payload))
        except wire.WireError as exc:
            return self._bad("meta", str(exc))
        seq, t = meta["seq"], meta["t_capture_ns"]
        self.t_latest = max(self.t_latest, t)
        frame = np.frombuffer(payload, dtype=np.uint8).reshape(meta["shape"])  # a view: payload is kept
        self.held.append((now, seq, t, frame))
        return True

    # -- placing frames, finishing episodes ---------------------------------------------
    def poll(self, now: float) -> list[dict[str, Any]]:
        """Place the frames that waited long enough; finish the episodes whose end did.
        Returns the sequences kept by this call (their manifest entries)."""
        while self.held and now - self.held[0][0] >= self.grace_s:
            self._place(*self.held.popleft()[1:])
        done = []
        while self.episodes and self.episodes[0].end_arrival is not None \
                and now - self.episodes[0].end_arrival >= 2 * self.grace_s:
            done.extend(self._finish(self.episodes.pop(0), complete=True))
        return done

    def close(self) -> list[dict[str, Any]]:
        """At stop: place every held frame, finish every episode (open ones are incomplete)."""
        while self.held:
            self._place(*self.held.popleft()[1:])
        done = []
        while self.episodes:
            ep = self.episodes.pop(0)
            done.extend(self._finish(ep, complete=ep.t_end is not None))
        self.write_manifest()
        return done

    def _place(self, seq: int, t: int, frame: np.ndarray) -> None:
        ep = next((e for e in reversed(self.episodes) if e.t_start <= t), None)
        if ep is None or (ep.t_end is not None and t >= ep.t_end):
            self.counters["outside_episode"] += 1
            return
        if ep.n_frames and frame.shape != _shape_of(ep):
            self._bad("shape", f"episode {ep.id!r}: frame {frame.shape}, the episode's are {_shape_of(ep)}")
            return
        if ep.last_seq is not None:
            if seq <= ep.last_seq:   # seq increases within an episode (it may restart with the next)
                self._bad("seq", f"episode {ep.id!r}: seq {seq} after {ep.last_seq}")
                return
            ep.seq_gaps += seq - ep.last_seq - 1
        ep.first_seq = seq if ep.first_seq is None else ep.first_seq
        ep.last_seq, ep.n_frames = seq, ep.n_frames + 1
        ep.t_first = t if ep.t_first is None else ep.t_first
        ep.t_last = t
        if ep.writer is None:
            ep.frames.append(frame)
            ep.t_captures.append(t)
            if len(ep.frames) >= FPS_PROBE:
                self._open(ep)
        else:
            ep.writer.write(frame)

    def _open(self, ep: _Episode) -> None:
        from flexstate.data import VideoWriter  # OpenCV: only when recording

        ep.fps = self.fps or _measured_fps(ep.t_captures)
        folder = self.root / _safe(ep.label if ep.label is not None else self.unlabelled)
        name = _safe(ep.id)
        path, k = folder / f"{name}.avi", 1
        while path.exists() or (folder / f".{path.stem}.part.avi").exists():
            path, k = folder / f"{name}-{k}.avi", k + 1
        ep.path = path
        ep.writer = VideoWriter(folder / f".{path.stem}.part.avi", ep.fps, ep.frames[0].shape)
        for f in ep.frames:
            ep.writer.write(f)
        ep.frames.clear()

    def _finish(self, ep: _Episode, *, complete: bool) -> list[dict[str, Any]]:
        self.t_finished = max(self.t_finished, ep.t_end if ep.t_end is not None else self.t_latest)
        if ep.n_frames == 0:
            self.say(f"episode {ep.id!r}: no frames, nothing written")
            return []
        if ep.writer is None:
            self._open(ep)
        ep.writer.close()
        part = ep.writer.path
        assert ep.path is not None
        if not complete and not self.keep_incomplete:
            part.unlink(missing_ok=True)
            self.counters["discarded"] += ep.n_frames
            self.say(f"episode {ep.id!r}: still open at the stop, {ep.n_frames} frames not kept "
                     "(--keep-incomplete keeps them)")
            return []
        part.rename(ep.path)
        self.counters["recorded"] += ep.n_frames
        entry = {"path": str(ep.path.relative_to(self.root)), "episode": ep.id, "label": ep.label,
                 "frames": ep.n_frames, "fps": ep.fps, "first_seq": ep.first_seq,
                 "last_seq": ep.last_seq, "seq_gaps": ep.seq_gaps, "t_first_capture_ns": ep.t_first,
                 "t_last_capture_ns": ep.t_last, "complete": complete, "ended_by":
                 ep.ended_by if complete else "stop"}
        self.kept.append(entry)
        self.write_manifest()
        gaps = f", {ep.seq_gaps} frames missing from the sender's numbering" if ep.seq_gaps else ""
        self.say(f"recorded {entry['path']}: {ep.n_frames} frames at {ep.fps:g} fps{gaps}")
        return [entry]

    def write_manifest(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        doc = {"v": 1, "source": self.source, "started_ns": self.t_started,
               "sequences": self.kept, "counters": self.counters}
        tmp = self.root / f".{MANIFEST}.part"
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(self.root / MANIFEST)

    def _bad(self, reason: str, detail: str) -> bool:
        c = self.counters
        c["bad"] += 1
        c["bad_reasons"][reason] = c["bad_reasons"].get(reason, 0) + 1
        if c["bad"] <= 5:
            self.say(f"rejected a frame: {detail}" + ("; further ones are only counted" if c["bad"] == 5 else ""))
        return False

    def _reject_control(self, detail: str) -> bool:
        self.counters["control_rejected"] += 1
        self.say(f"rejected an episode message: {detail}")
        return False


def _shape_of(ep: _Episode) -> tuple[int, ...]:
    return ep.frames[0].shape if ep.writer is None else ep.writer.shape


def _measured_fps(t_captures: list[int]) -> float:
    """The frame rate from the capture times (median interval); 30 when there is one frame."""
    if len(t_captures) < 2:
        return 30.0
    dt = float(np.median(np.diff(np.asarray(t_captures, dtype=np.int64))))
    return round(1e9 / dt, 2) if dt > 0 else 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="dataset folder to write (DIR/<label>/<episode>.avi, DIR/recording.json)")
    parser.add_argument("--episodes", type=int, default=None, metavar="N",
                        help="stop after N episodes are written (default: run until Ctrl-C)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate written into the videos (default: measured from the "
                             "frames' capture times)")
    parser.add_argument("--unlabelled", default="unlabelled", metavar="NAME",
                        help="folder for episodes whose start carries no label (default: unlabelled)")
    parser.add_argument("--keep-incomplete", action="store_true",
                        help="also keep an episode still open when the recorder stops")
    parser.add_argument("--grace", type=float, default=GRACE_S, metavar="S",
                        help=f"how long a frame waits for a late episode message (default {GRACE_S:g})")
    add_client_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import zenoh

    if (args.episodes is not None and args.episodes <= 0) or (
            args.duration is not None and args.duration <= 0) or (
            args.fps is not None and args.fps <= 0) or args.grace < 0:
        raise FlexstateError("--episodes, --duration and --fps must be > 0, --grace >= 0")
    keys = keys_from_args(args)
    root = Path(args.output)
    if root.exists() and not root.is_dir():
        raise FlexstateError(f"{root}: exists and is not a folder")

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    rec = Recorder(root, grace_s=args.grace, fps=args.fps, unlabelled=args.unlabelled,
                   keep_incomplete=args.keep_incomplete, say=say,
                   source={"frames": keys.frames, "episode": keys.episode})
    control: deque[tuple[float, bytes]] = deque()   # appended from Zenoh's thread
    stop = [False]

    def on_signal(signum: int, _frame: Any) -> None:
        stop[0] = True

    try:
        session = open_session(args)
    except NoAnswerError as exc:
        raise FlexstateError(str(exc)) from None
    previous = signal.signal(signal.SIGTERM, on_signal)
    deadline = time.monotonic() + args.duration if args.duration else None
    with session:
        frames_sub = session.declare_subscriber(keys.frames, zenoh.handlers.RingChannel(CHANNEL_CAPACITY))
        ep_sub = session.declare_subscriber(
            keys.episode, lambda s: control.append((time.monotonic(), s.payload.to_bytes())))
        # Announced after the subscribers: whoever sees the token knows they are in place.
        token = session.liveliness().declare_token(keys.recorder)
        say(f"recording {keys.frames} into {root} (Ctrl-C stops)")
        rec.write_manifest()

        def take_frames(limit: int) -> int:
            n = 0
            while n < limit and (sample := frames_sub.try_recv()) is not None:
                att = sample.attachment
                rec.on_frame(sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                             time.monotonic())
                n += 1
            return n

        try:
            while not stop[0] and (deadline is None or time.monotonic() < deadline):
                while control:
                    arrival, payload = control.popleft()
                    rec.on_episode(payload, arrival)
                n = take_frames(256)
                rec.poll(time.monotonic())
                if args.episodes and len(rec.kept) >= args.episodes:
                    break
                if n == 0:
                    time.sleep(0.002)
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGTERM, previous)
            # Anything that came in before the stop is placed now.
            take_frames(CHANNEL_CAPACITY)
            while control:
                arrival, payload = control.popleft()
                rec.on_episode(payload, arrival)
            token.undeclare()
            ep_sub.undeclare()
            frames_sub.undeclare()
            rec.close()
    c = rec.counters
    say(f"flexstate record: {len(rec.kept)} sequences, {c['recorded']} frames written to {root}; "
        f"{c['received']} received, {c['outside_episode']} outside an episode, {c['bad']} rejected"
        + (f", {c['discarded']} of an unfinished episode not kept" if c["discarded"] else ""))
    return 0
