"""``flexstate record``: a Zenoh frame stream to a labelled dataset on disk.

Subscribes to ``<prefix>/<cam>/frames`` and ``<prefix>/<cam>/episode`` -- what the daemon
reads -- and writes every episode as one lossless video, ``DIR/<label>/<episode>.avi``
(FFV1: the frames read back bit-identical), the layout ``flexstate train``, ``evaluate`` and
``replay`` take. ``DIR/recording.json`` lists what was recorded, with the frame numbers,
the holes in the sender's numbering (frames lost on the way) and the counters.

Episodes and frames travel on different keys and Zenoh does not order across keys, so the
recorder orders them by the sender's clock with the daemon's rule (``wire.applies_before``,
as ``flexstate_service``'s ``Pipeline._due``): episode messages apply one after the other in the order they came, each
before the first frame captured at or after its ``t_ns``, or -- the bound on a sender's clock
-- before any frame that arrived ``--grace`` seconds or more after it (a message without
``t_ns`` applies where it arrived among the frames). So one absurd stamp (a start at 2**63-1,
a frame far in the future, a sender clock stepped back) costs at most ``--grace`` seconds of
frames, never the rest of the recording. A frame is placed once it has waited ``--grace``
(time for a late episode message to arrive); an episode is finished when its ``end`` applies
(a frame after it is placed, or the ``end`` waited ``--grace`` with no earlier frame
waiting). A video is written under a hidden ``.part`` name and renamed when its episode is
finished, so the folder only ever shows whole episodes; an episode still open when the
recorder stops is deleted unless ``--keep-incomplete``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import re
import signal
import statistics
import sys
import time
from collections import deque
from collections.abc import Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.errors import FlexstateError

from . import wire
from ._session import add_client_arguments, client_config, keys_from_args, open_session

__all__ = ["HELP", "add_arguments", "run", "Recorder", "read_recording"]

HELP = "record a Zenoh frame stream into a labelled dataset (one lossless video per episode)"

GRACE_S = wire.SENDER_CLOCK_BOUND_S   # the daemon's bound on a sender's clock, as the default --grace
FPS_PROBE = 32             # frames buffered to measure an episode's frame rate before writing
INBOX_BYTES = 512 * 2**20  # frames waiting for the recorder; beyond, new ones are dropped (counted)
MANIFEST = "recording.json"       # the summary: runs and their counters
SEQUENCES = "recording.jsonl"     # one line per recorded sequence, appended
NAME_BYTES = 80            # of a label or episode id in a file name (the limit is 255)
REPORT_S = 10.0            # between progress lines on stderr


def _name(text: str) -> str:
    """A file or folder name for ``text``: word characters, '.', '-'; never hidden, never the
    manifest's name. When it had to be changed, a hash of the original keeps two different
    labels apart ("pick up" and "pick_up", two labels in another script)."""
    safe = re.sub(r"[^\w.-]+", "_", text).lstrip(".") or "_"
    while len(safe.encode()) > NAME_BYTES:
        safe = safe[:-1]
    if safe != text or safe.lower() in (MANIFEST, SEQUENCES):
        safe = f"{safe}-{hashlib.sha1(text.encode()).hexdigest()[:6]}"
    return safe


@dataclass(frozen=True)
class _Event:
    """An episode message waiting to apply: ``t_ns`` the sender's stamp (None: it applies
    where it arrived, ``position`` the frames taken in before it), ``arrival`` when it came."""

    kind: str
    episode: str
    label: str | None
    name: str | None      # the sender's name for the sequence (the video's name), else the id
    t_ns: int | None
    arrival: float
    position: int


@dataclass
class _Episode:
    id: str
    label: str | None
    name: str | None = None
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
    failed: str | None = None     # why this episode's video could not be written


class Recorder:
    """The recorder's logic without Zenoh: feed it episode messages and frames with their
    arrival time (``now``, monotonic seconds), call ``poll(now)``; videos go under ``root``.

    ``poll``'s ``now`` is the recorder's horizon: a caller with frames still waiting to be
    fed passes the arrival time of the oldest of them, so nothing is placed or finished
    ahead of frames that came in earlier.

    Counters: ``received`` frames, ``recorded`` (in a kept video), ``bad`` (with
    ``bad_reasons``), ``outside_episode`` (placed where no episode was open),
    ``control_rejected``, ``discarded`` (frames of episodes not
    kept: open at the stop, or whose video could not be written -- ``write_errors``),
    ``overflow`` (set by the caller: frames it dropped before they got here)."""

    def __init__(self, root: str | Path, *, grace_s: float = GRACE_S, fps: float | None = None,
                 unlabelled: str = "unlabelled", keep_incomplete: bool = False,
                 source: dict[str, Any] | None = None, say: Any = None,
                 max_episodes: int | None = None) -> None:
        self.root = Path(root)
        # --episodes N: at most N kept, whatever the drain at the stop still finishes.
        self.max_episodes = max_episodes
        self.grace_s = float(grace_s)
        self.fps = fps
        self.unlabelled = unlabelled
        self.keep_incomplete = keep_incomplete
        self.say = say or (lambda text: None)
        self.current: _Episode | None = None           # open where the placed frames are
        self.events: deque[_Event] = deque()           # episode messages not applied yet
        self.open_id: str | None = None                # the open episode once they all apply
        self.open_t_ns: int | None = None              # the t_ns of the start that opened it
        self.n_in = 0                                  # frames taken in (their positions)
        self.held: deque[tuple[float, int, int, int, np.ndarray]] = deque()  # (arrival, idx, seq, t, frame)
        self.done: list[dict[str, Any]] = []           # kept since the last poll
        self.broken = False                            # the manifest could not be written: stopped
        self.kept: list[dict[str, Any]] = []
        self.counters: dict[str, Any] = {"received": 0, "recorded": 0, "bad": 0, "bad_reasons": {},
                                         "outside_episode": 0, "control_rejected": 0, "discarded": 0,
                                         "write_errors": 0, "overflow": 0}
        self.earlier_runs, old_sequences = _read_summary(self.root)
        self.run = {"source": dict(source or {}), "started_ns": time.time_ns(), "counters": self.counters}
        self.sequences_file: Any = None    # recording.jsonl, opened for appending on first use
        if old_sequences:    # a version-1 manifest listed them itself: carried over once
            self._append(old_sequences)
            self.write_manifest()

    # -- input -------------------------------------------------------------------------
    def on_episode(self, payload: bytes, now: float) -> bool:
        try:
            msg = wire.check_episode_msg(payload)
        except wire.WireError as exc:
            return self._reject_control(str(exc))
        # Messages apply in the order they came (as in the daemon), so whether one is refused
        # is known now, from the state they all leave.
        ep, t_ns = msg["episode"], msg.get("t_ns")
        if msg["kind"] == "start":
            # The same start again (a resent message) is refused; one of the open episode's id
            # stamped later is the sender beginning it anew: the stale one ends, superseded.
            if self.open_id == ep and (t_ns is None or self.open_t_ns is None or t_ns <= self.open_t_ns):
                return self._reject_control(f"duplicate_start: a second start of {ep!r}")
            self.open_id, self.open_t_ns = ep, t_ns   # a start ends the open episode (superseded)
        elif self.open_id != ep:
            return self._reject_control(f"end of {ep!r} matches no open episode")
        else:
            self.open_id = self.open_t_ns = None
        self.events.append(_Event(msg["kind"], ep, msg.get("label"), msg.get("name"), t_ns,
                                  now, self.n_in))
        return True

    def on_frame(self, payload: bytes, attachment: Sized | None, now: float) -> bool:
        """A frame sample. ``attachment`` is the metadata's bytes, or only something with its
        size when it is over ``wire.MAX_ATTACHMENT_BYTES`` (the Zenoh callback copies no
        more): the size is checked before anything is decoded, as in the daemon."""
        self.counters["received"] += 1
        if attachment is not None and len(attachment) > wire.MAX_ATTACHMENT_BYTES:
            return self._bad("attachment_size", f"metadata of {len(attachment)} bytes, "
                                                f"at most {wire.MAX_ATTACHMENT_BYTES}")
        try:
            meta = wire.check_frame_meta(attachment, len(payload))
        except wire.WireError as exc:
            return self._bad("meta", str(exc))
        frame = np.frombuffer(payload, dtype=np.uint8).reshape(meta["shape"])  # a view: payload is kept
        self.held.append((now, self.n_in, meta["seq"], meta["t_capture_ns"], frame))
        self.n_in += 1
        return True

    def step(self, frames: deque, control: deque, now: float, limit: int) -> int:
        """Take every waiting episode message and up to ``limit`` waiting frames (each
        ``(arrival, ...)``, oldest first), then poll -- at the arrival time of the oldest frame
        still waiting, if any: a recorder that fell behind places and finishes nothing ahead
        of frames that came in before. Returns the number of frames taken."""
        if self.broken:
            return 0
        while control:
            arrival, message = control.popleft()
            self.on_episode(message, arrival)
        n = 0
        while n < limit and frames:
            arrival, payload, attachment = frames.popleft()
            self.on_frame(payload, attachment, arrival)
            n += 1
        self.poll(min(now, frames[0][0]) if frames else now)
        return n

    # -- placing frames, finishing episodes ---------------------------------------------
    def poll(self, now: float) -> list[dict[str, Any]]:
        """Place the frames that waited long enough; apply the episode messages that waited
        long enough with no earlier frame left. Returns the sequences kept since the last
        call (their manifest entries)."""
        while self.held and now - self.held[0][0] >= self.grace_s:
            self._place(*self.held.popleft())
        # A message that has waited the grace applies to every frame still to come (they
        # arrive later still); only a waiting frame it does not apply to holds it back.
        while self.events and now - self.events[0].arrival >= self.grace_s and (
                not self.held or self._due(self.events[0], *self.held[0][:4])):
            self._apply(self.events.popleft())
        done, self.done = self.done, []
        return done

    def close(self) -> list[dict[str, Any]]:
        """At stop: place every held frame, apply every message, finish the episode still
        open (incomplete)."""
        if self.broken:
            return []
        while self.held:
            self._place(*self.held.popleft())
        while self.events:
            self._apply(self.events.popleft())
        if self.current is not None:
            self._finish(self.current, complete=False)
            self.current = None
        self.write_manifest()
        if self.sequences_file is not None:
            self.sequences_file.close()
            self.sequences_file = None
        done, self.done = self.done, []
        return done

    def _due(self, ev: _Event, arrival: float, idx: int, seq: int, t: int) -> bool:
        """Does ``ev`` apply before this frame? The daemon's rule (``wire.applies_before``): by
        the sender's clock, bounded by arrival: a frame that came ``grace_s`` after the message
        comes after it whatever its stamp (one that came before it, by arrival, never by the
        bound: with ``--grace 0`` a frame taken in at the message's instant but ahead of it)."""
        after = arrival > ev.arrival or (arrival == ev.arrival and idx >= ev.position)
        if ev.t_ns is None:
            return after
        return wire.applies_before(ev.t_ns, ev.arrival, t, arrival, self.grace_s if after else math.inf)

    def _apply(self, ev: _Event) -> None:
        ep = self.current
        if ep is not None:   # an end of it, or a start that supersedes it (checked on arrival)
            ep.ended_by = "end" if ev.kind == "end" else "superseded"
            self._finish(ep, complete=True)
            self.current = None
        if ev.kind == "start":
            self.current = _Episode(ev.episode, ev.label, ev.name)

    def _place(self, arrival: float, idx: int, seq: int, t: int, frame: np.ndarray) -> None:
        while self.events and self._due(self.events[0], arrival, idx, seq, t):
            self._apply(self.events.popleft())
        ep = self.current
        if ep is None:
            self.counters["outside_episode"] += 1
            return
        if ep.failed:                 # its video is lost; its frames are counted as discarded
            ep.n_frames += 1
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
        try:
            if ep.writer is None:
                ep.frames.append(frame)
                ep.t_captures.append(t)
                if len(ep.frames) >= FPS_PROBE:
                    self._open(ep)
            else:
                ep.writer.write(frame)
        except Exception as exc:  # noqa: BLE001 - a disk or codec failure loses one episode, not the recorder
            self._fail(ep, exc)

    def _open(self, ep: _Episode) -> None:
        from flexstate.io.data import VideoWriter  # OpenCV: only when recording

        ep.fps = self.fps or _measured_fps(ep.t_captures)
        folder = self.root / _name(ep.label if ep.label is not None else self.unlabelled)
        name = _name(ep.name or ep.id)
        path, k = folder / f"{name}.avi", 1
        while path.exists() or (folder / f".{path.stem}.part.avi").exists():
            path, k = folder / f"{name}-{k}.avi", k + 1
        ep.path = path
        ep.writer = VideoWriter(folder / f".{path.stem}.part.avi", ep.fps, ep.frames[0].shape)
        for f in ep.frames:
            ep.writer.write(f)
        ep.frames.clear()

    def _fail(self, ep: _Episode, exc: BaseException) -> None:
        ep.failed = f"{type(exc).__name__}: {exc}"
        self.counters["write_errors"] += 1
        self.say(f"episode {ep.id!r}: cannot write its video ({ep.failed}); its frames are not kept")
        self._drop_part(ep)

    def _drop_part(self, ep: _Episode) -> None:
        if ep.writer is not None:
            try:
                ep.writer.close(check=False)   # deleted anyway
            finally:
                ep.writer.path.unlink(missing_ok=True)
                try:   # a label folder this episode made and nothing else filled: train refuses it
                    ep.writer.path.parent.rmdir()
                except OSError:
                    pass   # other videos in it (or not empty for another reason): it stays
        ep.frames.clear()

    def _finish(self, ep: _Episode, *, complete: bool) -> None:
        if ep.n_frames == 0:
            self.say(f"episode {ep.id!r}: no frames, nothing written")
            return
        keep = complete or self.keep_incomplete
        beyond = self.max_episodes is not None and len(self.kept) >= self.max_episodes
        if beyond and not ep.failed:
            keep = False
            self._drop_part(ep)
            self.say(f"episode {ep.id!r}: beyond the {self.max_episodes} asked for (--episodes), "
                     f"{ep.n_frames} frames not kept")
        elif not ep.failed and not keep:
            self._drop_part(ep)
            self.say(f"episode {ep.id!r}: still open at the stop, {ep.n_frames} frames not kept "
                     "(--keep-incomplete keeps them)")
        elif not ep.failed:
            try:
                if ep.writer is None:
                    self._open(ep)
                ep.writer.close()   # checks the file: OpenCV's writer fails silently (a full disk)
                assert ep.path is not None
                ep.writer.path.rename(ep.path)
            except Exception as exc:  # noqa: BLE001 - see _place
                self._fail(ep, exc)
        if ep.failed or not keep:
            self.counters["discarded"] += ep.n_frames
            return
        self.counters["recorded"] += ep.n_frames
        entry = {"path": ep.path.relative_to(self.root).as_posix(), "episode": ep.id, "name": ep.name,
                 "label": ep.label,
                 "frames": ep.n_frames, "fps": ep.fps, "video_fps": ep.writer.fps,
                 "first_seq": ep.first_seq, "last_seq": ep.last_seq, "seq_gaps": ep.seq_gaps,
                 "t_first_capture_ns": ep.t_first, "t_last_capture_ns": ep.t_last,
                 "complete": complete, "ended_by": ep.ended_by if complete else "stop"}
        self.kept.append(entry)
        self.done.append(entry)
        self._append([entry], video=ep.path)
        gaps = f", {ep.seq_gaps} frames missing from the sender's numbering" if ep.seq_gaps else ""
        self.say(f"recorded {entry['path']}: {ep.n_frames} frames at {ep.fps:g} fps{gaps}")

    def progress(self) -> str:
        c = self.counters
        ep = self.current
        now = f"; episode {ep.id!r} open, {ep.n_frames} frames" if ep is not None else ""
        return (f"recording: {c['received']} frames received, {len(self.kept)} sequences written "
                f"({c['recorded']} frames){now}")

    def _append(self, entries: list[dict[str, Any]], video: Path | None = None) -> None:
        """One line per sequence at the end of recording.jsonl: the cost of an episode does
        not grow with the recording (rewriting one JSON document per episode did:
        docs/performance.md, *Small costs behind choices in the code*)."""
        if self.sequences_file is None:
            self.root.mkdir(parents=True, exist_ok=True)
            path = self.root / SEQUENCES
            self.sequences_file = open(path, "a+b")  # noqa: SIM115 - open for the recorder's life
            if self.sequences_file.tell():     # a line cut short (a crash, a full disk) ends here
                self.sequences_file.seek(-1, 2)
                if self.sequences_file.read(1) != b"\n":
                    self.sequences_file.write(b"\n")
        lines = b"".join(json.dumps({**e, "run_started_ns": e.get("run_started_ns", self.run["started_ns"])},
                                    ensure_ascii=False).encode() + b"\n" for e in entries)
        try:
            self.sequences_file.write(lines)
            self.sequences_file.flush()
        except OSError as exc:
            also = f"; {video} is whole but not listed" if video is not None else ""
            self._broken(self.root / SEQUENCES, exc, also)

    def write_manifest(self) -> None:
        """The summary (recording.json: every run and its counters, the sequences' file):
        small, rewritten at the start, on the progress timer and at the stop."""
        self.root.mkdir(parents=True, exist_ok=True)
        doc = {"v": 2, "sequences": SEQUENCES, "runs": self.earlier_runs + [self.run]}
        tmp = self.root / f".{MANIFEST}.part"
        try:
            tmp.write_text(json.dumps(doc, indent=2, ensure_ascii=False) + "\n")
            tmp.replace(self.root / MANIFEST)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            self._broken(self.root / MANIFEST, exc, "")

    def _broken(self, path: Path, exc: OSError, also: str) -> None:
        """The manifest cannot be written (a full disk): nothing recorded from here on could
        be listed, so the recorder stops, in one line. What is listed is whole."""
        self.broken = True
        if self.sequences_file is not None:
            try:
                self.sequences_file.close()
            except OSError:
                pass
            self.sequences_file = None
        if self.current is not None:          # its part file only takes the space
            self._drop_part(self.current)
            self.current = None
        raise FlexstateError(f"{path}: cannot write the manifest ({exc.strerror or exc}); recording "
                             f"stopped{also}; the {len(self.kept)} sequences listed in "
                             f"{self.root / SEQUENCES} are whole") from None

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


class _Size:
    """The size of an attachment not copied (over wire.MAX_ATTACHMENT_BYTES)."""

    __slots__ = ("n",)

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n


def _read_summary(root: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The runs a summary already in ``root`` lists (this run is added to them, not over
    them), and the sequences of a version-1 manifest (which listed them itself)."""
    path = root / MANIFEST
    if not path.exists():
        return [], []
    try:
        doc = json.loads(path.read_text())
        if doc.get("v") == 1 and isinstance(doc.get("sequences"), list):
            return list(doc.get("runs", [])), doc["sequences"]
        if doc.get("v") != 2 or doc.get("sequences") != SEQUENCES or not isinstance(doc.get("runs"), list):
            raise ValueError("not a flexstate recording manifest")
        return doc["runs"], []
    except (OSError, ValueError, AttributeError) as exc:
        raise FlexstateError(f"{path}: {exc}; record into another folder") from None


def read_recording(root: str | Path) -> dict[str, Any]:
    """What a recording folder holds: ``{"runs": [...], "sequences": [...]}`` (the summary's
    runs, the sequences' lines in the order they were written; a line cut short by a crash
    or a full disk is skipped)."""
    root = Path(root)
    runs, sequences = _read_summary(root)
    path = root / SEQUENCES
    if path.exists():
        for line in path.read_bytes().splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict):
                sequences.append(entry)
    return {"runs": runs, "sequences": sequences}


def _shape_of(ep: _Episode) -> tuple[int, ...]:
    return ep.frames[0].shape if ep.writer is None else ep.writer.shape


def _measured_fps(t_captures: list[int]) -> float:
    """The frame rate from the capture times (median interval); 30 when it cannot be told."""
    if len(t_captures) < 2:
        return 30.0
    dt = statistics.median(b - a for a, b in zip(t_captures, t_captures[1:], strict=False))
    if dt <= 0:
        return 30.0
    fps = 1e9 / dt
    return round(fps, 2) if fps >= 1 else fps     # never rounded to 0 (a slow time-lapse)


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


def _check_role(args: argparse.Namespace) -> None:
    """FlexstateError when the session's certificate is a role the secured router's rules do
    not let receive frames and episode messages: through the router it would record nothing,
    in silence."""
    from flexstate_service.security import role_lacks

    conf = client_config(args)
    for what in ("frames", "episode"):
        lack = role_lacks(conf, args.prefix, "subscribe", what)
        if lack:
            where = f"--zenoh-config {args.zenoh_config}: " if args.zenoh_config else ""
            raise FlexstateError(f"{where}{lack}; `flexstate record` has no role of its own in a secured "
                                 "deployment yet: it records beside the daemon, not through the router")


def run(args: argparse.Namespace) -> int:
    if any(v is not None and not (math.isfinite(v) and v > 0)
           for v in (args.episodes, args.duration, args.fps)) or not (
            math.isfinite(args.grace) and args.grace >= 0):
        raise FlexstateError("--episodes, --duration and --fps must be > 0, --grace >= 0")
    keys = keys_from_args(args)
    _check_role(args)
    root = Path(args.output)
    if root.exists() and not root.is_dir():
        raise FlexstateError(f"{root}: exists and is not a folder")
    import cv2

    # A full disk makes OpenCV warn once per frame; the recorder says it once per episode.
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    rec = Recorder(root, grace_s=args.grace, fps=args.fps, unlabelled=args.unlabelled,
                   keep_incomplete=args.keep_incomplete, say=say, max_episodes=args.episodes,
                   source={"frames": keys.frames, "episode": keys.episode})
    # Filled from Zenoh's threads with each sample's arrival time, so that a recorder that
    # falls behind still orders by when things came, not by when it got to them.
    frames: deque[tuple[float, bytes, bytes | _Size | None]] = deque()
    control: deque[tuple[float, bytes]] = deque()
    overflow = [0]                    # frames dropped because the recorder fell behind

    def on_frame(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        if len(frames) * max(len(payload), 1) > INBOX_BYTES:
            overflow[0] += 1            # counted by this thread only; shows as seq gaps too
            return
        att = sample.attachment
        if att is not None:             # metadata too big to be a frame's is not copied
            att = att.to_bytes() if len(att) <= wire.MAX_ATTACHMENT_BYTES else _Size(len(att))
        frames.append((time.monotonic(), payload, att))

    stop = [False]

    def on_signal(signum: int, _frame: Any) -> None:
        stop[0] = True   # Ctrl-C and SIGTERM alike: the loop ends between two steps

    session = open_session(args)   # NoAnswerError is a FlexstateError: one line, exit 2
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    deadline = time.monotonic() + args.duration if args.duration else None
    with session:
        frames_sub = session.declare_subscriber(keys.frames, on_frame)
        ep_sub = session.declare_subscriber(
            keys.episode, lambda s: control.append((time.monotonic(), s.payload.to_bytes())))
        # Announced after the subscribers: whoever sees the token knows they are in place.
        token = session.liveliness().declare_token(keys.recorder)
        say(f"recording {keys.frames} into {root} (Ctrl-C stops)")
        rec.write_manifest()
        next_report = time.monotonic() + REPORT_S
        try:
            while not stop[0] and (deadline is None or time.monotonic() < deadline):
                rec.counters["overflow"] = overflow[0]
                if rec.step(frames, control, time.monotonic(), 256) == 0:
                    time.sleep(0.002)
                if time.monotonic() >= next_report:   # a sign of life on a long recording
                    next_report += REPORT_S
                    say(rec.progress())
                    rec.write_manifest()              # the counters, every REPORT_S
                if args.episodes and len(rec.kept) >= args.episodes:
                    break
        finally:
            token.undeclare()
            ep_sub.undeclare()
            frames_sub.undeclare()
            rec.step(frames, control, time.monotonic(), len(frames))  # what came before the stop
            rec.counters["overflow"] = overflow[0]
            rec.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    c = rec.counters
    say(f"flexstate record: {len(rec.kept)} sequences, {c['recorded']} frames written to {root}; "
        f"{c['received']} received, {c['outside_episode']} outside an episode, {c['bad']} rejected"
        + (f", {c['discarded']} not kept (unfinished episode or write error)" if c["discarded"] else "")
        + (f", {c['overflow']} dropped (the recorder fell behind)" if c["overflow"] else ""))
    return 0
