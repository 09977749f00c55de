"""``flexstate view``: a live web page of every camera the daemon serves.

One Zenoh session in this process subscribes to ``<prefix>/*/belief``, ``/decision`` (an
advanced subscriber asking for the history, as ``flexstate sub``), ``/preview``, the
``alive`` liveliness tokens, and, for the labels that say whether a decision was right,
``/episode`` (a sender's ``start`` may carry the label and the sequence's name) and
``/outcome`` (the told outcome of an episode, sent to the daemon for on-line learning, here
only read); it asks every camera's ``status`` queryable once a second. What arrives goes into
``LiveState`` (one lock, a revision counter); the page gets it by Server-Sent Events from
``/events``.

Why the standard library's ``http.server`` (``ThreadingHTTPServer``): the page has a handful
of viewers at most, SSE is plain HTTP/1.x writes that a thread per client does well, and it
needs no dependency (aiohttp and starlette/uvicorn are not installed here and would bring an
event loop that Zenoh's callback threads would have to cross into). Each client's thread
waits on the state's condition and sends what changed since *its* cursor, at most
``PUSH_HZ`` times a second, so a slow client gets bigger updates, not a growing queue.

The page is three files shipped in the package (``static/``): no CDN, no build step.
"""

from __future__ import annotations

import argparse
import base64
import ipaddress
import json
import signal
import socket
import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from . import wire
from ._session import NoAnswerError, client_config, describe_endpoints
from .zenoh_args import add_zenoh_arguments

__all__ = ["HELP", "add_arguments", "run", "LiveState", "Cursor", "sse_event", "make_server",
           "parse_http", "ViewSession"]

HELP = ("a live web page: each camera's frames with key points and the model's mask, beliefs, "
        "decisions (right or wrong where the label is known) and status")

DEFAULT_HTTP = "127.0.0.1:8080"
PUSH_HZ = 20              # most updates a second to one page
HEARTBEAT_S = 10.0        # an SSE comment when nothing changed, so proxies and the page see life
STATUS_PERIOD_S = 1.0     # status queries
MAX_TRACE = 20_000        # beliefs kept per episode for the plot (a 20 s episode at 1 kHz)
DECISIONS_KEPT = 12
LATENCY_WINDOW_S = 5.0    # p99 over the beliefs of the last few seconds
EPISODES_KEPT = 5_000     # per camera: labels, names and decisions of this many episodes (the tally)
MAX_CAMS = 64             # cameras this view keeps (each costs its traces and tally): --max-cams
FORGET_S = 600.0          # a camera offline and silent this long leaves the page
MAX_CONNECTIONS = 64      # HTTP connections (a thread each) at once; more are answered 503
MAX_STREAMS = 16          # of them event streams (open pages)
IDLE_TIMEOUT_S = 10.0     # a connection silent this long is closed (a page's stream writes every 10 s)
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/view.js": ("view.js", "text/javascript; charset=utf-8"),
                "/view.css": ("view.css", "text/css; charset=utf-8")}


# The tab's icon, here rather than in static/ (the package data lists html, js and css): a
# browser asks for /favicon.ico on every page load, and a 404 there was the page's one error.
FAVICON = (b'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 32 32"><rect width="32" height="32" '
           b'rx="6" fill="#1b1f27"/><path d="M4 24 L11 14 L17 19 L28 6" fill="none" stroke="#5aa9e6" '
           b'stroke-width="3" stroke-linecap="round" stroke-linejoin="round"/>'
           b'<circle cx="28" cy="6" r="3" fill="#f2c14e"/></svg>')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--http", default=DEFAULT_HTTP, metavar="HOST:PORT",
                        help=f"where the page is served (default {DEFAULT_HTTP}; bind another "
                             "host only on a network you trust: the page has no login)")
    parser.add_argument("--prefix", default=wire.DEFAULT_PREFIX,
                        help=f"key expression prefix (default: {wire.DEFAULT_PREFIX})")
    parser.add_argument("--cam", action="append", default=None, metavar="ID",
                        help="show this camera (repeatable; default: every camera found alive)")
    parser.add_argument("--status-period", type=float, default=STATUS_PERIOD_S, metavar="S",
                        help=f"seconds between status queries (default {STATUS_PERIOD_S:g})")
    parser.add_argument("--allow-host", action="append", default=None, metavar="NAME",
                        help="a host name the page is reached by, besides the --http host, this "
                             "machine's name, localhost and IP addresses (repeatable): requests for "
                             "other names are refused (DNS rebinding)")
    parser.add_argument("--max-cams", type=int, default=MAX_CAMS, metavar="N",
                        help=f"most cameras the view keeps (default {MAX_CAMS}); beyond it an offline one "
                             "is forgotten to make room, and one offline and silent for "
                             f"{FORGET_S:g} s leaves the page anyway")
    add_zenoh_arguments(parser)


def parse_http(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--http {text!r}: use HOST:PORT, e.g. {DEFAULT_HTTP}")
    return host.strip("[]"), int(port)


def sse_event(event: str, data: Any, event_id: int | None = None) -> bytes:
    """One Server-Sent Event: ``event:``, one ``data:`` line per line of the JSON text, a blank
    line. (JSON from ``json.dumps`` has no newline, but a field must never carry one raw.)"""
    text = data if isinstance(data, str) else json.dumps(data, separators=(",", ":"), allow_nan=False)
    lines = [f"event: {event}"]
    if event_id is not None:
        lines.append(f"id: {event_id}")
    lines += [f"data: {line}" for line in text.split("\n")]
    return ("\n".join(lines) + "\n\n").encode("utf-8")


def _finite(x: float | None, nd: int = 4) -> float | None:
    return None if x is None or x != x or x in (float("inf"), float("-inf")) else round(float(x), nd)


def _field(m: Any, name: str) -> Any:
    return m.get(name) if isinstance(m, dict) else None


def _str(x: Any) -> str | None:
    return x if isinstance(x, str) else None


def _int(x: Any) -> int | None:
    return x if isinstance(x, int) and not isinstance(x, bool) else None


def _reasons(x: Any) -> dict[str, int]:
    """``counters.bad_reasons`` as the page shows it: {reason: count}, integers only, a few."""
    if not isinstance(x, dict):
        return {}
    good = [(k, v) for k, v in x.items() if isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)]
    return dict(sorted(good, key=lambda kv: -kv[1])[:8])


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(q / 100.0 * len(v)))]


@dataclass
class Trace:
    """The posterior over one episode's processed frames, for the plot."""

    serial: int                   # this view's number for the episode (ids may repeat)
    episode: str
    first_frame: int
    frames: list[int] = field(default_factory=list)          # frame - first_frame
    posteriors: list[list[float]] = field(default_factory=list)
    truncated: bool = False
    label: str | None = None
    decision_frame: int | None = None   # within the episode
    name: str | None = None             # the sender's name for the sequence
    decision: str | None = None         # the early decision's action

    def head(self) -> dict[str, Any]:
        return {"serial": self.serial, "episode": self.episode, "first_frame": self.first_frame,
                "label": self.label, "name": self.name,
                "truncated": self.truncated, "decision_frame": self.decision_frame,
                "decision": self.decision, "correct": _verdict(self.decision, self.label)}


def _verdict(action: str | None, label: str | None) -> bool | None:
    """Right (True), wrong (False), or not known: no label, no action, or the method's
    ``unknown`` (an episode unlike the training: it abstained)."""
    if label is None or action is None or action == "unknown":
        return None
    return action == label


@dataclass
class EpisodeFacts:
    """What this view learnt of one episode, from whichever message said it."""

    label: str | None = None
    label_from: str | None = None       # "start", "decision", "status" or "outcome"
    name: str | None = None
    early: str | None = None            # the early decision's action
    final: str | None = None

    def set_label(self, label: str | None, source: str) -> bool:
        """An outcome (told after the fact) wins over what the start or the daemon said."""
        if not label or (self.label_from == "outcome" and source != "outcome") or label == self.label:
            return False
        self.label, self.label_from = label, source
        return True


@dataclass
class Camera:
    cam: str
    alive: bool = False
    actions: list[str] = field(default_factory=list)
    belief: dict[str, Any] | None = None
    belief_rev: int = 0
    trace: Trace | None = None
    previous: Trace | None = None
    decisions: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=DECISIONS_KEPT))
    decisions_seen: set[tuple[Any, ...]] = field(default_factory=set)
    decision_rev: int = 0
    preview: dict[str, Any] | None = None
    preview_rev: int = 0
    status: dict[str, Any] | None = None
    status_rev: int = 0
    alive_rev: int = 0
    latencies: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=50_000))
    beliefs_received: int = 0
    episodes: OrderedDict[str, EpisodeFacts] = field(default_factory=OrderedDict)
    outcomes_received: int = 0
    counts: dict[str, dict[str, int]] = field(default_factory=lambda: {
        k: {"right": 0, "wrong": 0, "abstained": 0, "unlabelled": 0} for k in ("early", "final")})
    # Shown once a daemon said something of it (alive, a belief, a status...): episode and
    # outcome messages are sent *to* a daemon by anyone and make no camera on the page.
    shown: bool = False
    last_heard: float = 0.0

    def _count(self, f: EpisodeFacts, sign: int) -> None:
        for kind in ("early", "final"):
            action = getattr(f, kind)
            if action is not None:
                v = _verdict(action, f.label)
                bucket = "abstained" if action == "unknown" else "unlabelled" if v is None else "right" if v else "wrong"
                self.counts[kind][bucket] += sign

    def learn(self, episode: str, change: Any) -> Any:
        """``change(facts)`` on the episode's facts (created if new, the oldest forgotten
        beyond EPISODES_KEPT), keeping the tally's counts in step; returns what it returns."""
        f = self.episodes.get(episode)
        if f is None:
            f = self.episodes[episode] = EpisodeFacts()
            while len(self.episodes) > EPISODES_KEPT:
                self._count(self.episodes.popitem(last=False)[1], -1)
        self._count(f, -1)
        try:
            return change(f)
        finally:
            self._count(f, +1)

    def tally(self) -> dict[str, Any]:
        """Early and final decisions of the episodes this view remembers: right, wrong,
        abstained (``unknown``), and without a label."""
        return {"early": dict(self.counts["early"]), "final": dict(self.counts["final"]),
                "outcomes": self.outcomes_received}


@dataclass
class Cursor:
    """What one page has been sent: per camera the revisions and the trace position."""

    seen: dict[str, dict[str, Any]] = field(default_factory=dict)
    rev: int = -1


class LiveState:
    """Everything the page shows, fed from Zenoh's threads, read by the HTTP threads."""

    def __init__(self, prefix: str, cams: list[str] | None = None,
                 clock: Any = time.monotonic, wall: Any = time.time, max_cams: int = MAX_CAMS,
                 forget_s: float = FORGET_S) -> None:
        self.prefix = prefix
        self.only = set(cams) if cams else None
        self.cams: dict[str, Camera] = {c: Camera(c, shown=True) for c in cams or []}
        self.cond = threading.Condition()
        self.rev = 0
        self.bad = 0
        self.refused_cams = 0      # messages of a camera beyond max_cams (none of them offline to forget)
        self.unshowable = 0        # camera updates that could not be sent as JSON (dropped, the others sent)
        self.clock = clock
        self.wall = wall
        self.max_cams = max_cams
        self.forget_s = forget_s
        self._serial = 0
        # Whether this view's Zenoh session reaches anyone (a router or a peer): the page's
        # "connected" must not show when only the page's own link to this server is up.
        self.zenoh_linked: bool | None = None
        self.endpoints = ""

    def _camera(self, cam: str, shown: bool = True) -> Camera | None:
        """The camera ``cam`` (made if new; None when not shown here or over ``max_cams``).
        ``shown``: the message came from a daemon (it puts the camera on the page)."""
        if self.only is not None and cam not in self.only:
            return None
        c = self.cams.get(cam)
        if c is None:
            if self.only is None and len(self.cams) >= self.max_cams and not self._make_room():
                self.refused_cams += 1
                return None
            c = self.cams[cam] = Camera(cam)
        if shown and not c.shown:
            c.shown = True
            c.alive_rev += 1     # the page learns of it
        c.last_heard = self.clock()
        return c

    def _make_room(self) -> bool:
        """Forget one camera that is not alive: one never heard from a daemon first (a sender's
        episode messages only), else the longest silent. False when every one is alive."""
        idle = [c for c in self.cams.values() if not c.alive]
        if not idle:
            return False
        victim = min(idle, key=lambda c: (c.shown, c.last_heard))
        del self.cams[victim.cam]
        self._changed()
        return True

    def forget_silent(self) -> int:
        """Forget the cameras that are not alive and said nothing for ``forget_s`` (not those
        given with --cam); returns how many."""
        with self.cond:
            if self.only is not None:
                return 0
            now = self.clock()
            gone = [k for k, c in self.cams.items() if not c.alive and now - c.last_heard >= self.forget_s]
            for k in gone:
                del self.cams[k]
            if gone:
                self._changed()
            return len(gone)

    def _changed(self) -> None:
        self.rev += 1
        self.cond.notify_all()

    # -- inputs (Zenoh threads) -----------------------------------------------------------
    def on_alive(self, cam: str, alive: bool) -> None:
        with self.cond:
            if not alive and (cam not in self.cams or not self.cams[cam].shown):
                return     # a token gone of a camera this view forgot or never showed: nothing to show
            c = self._camera(cam)
            if c is None or c.alive == alive:
                return
            c.alive = alive
            c.alive_rev += 1
            self._changed()

    def on_belief(self, b: dict[str, Any]) -> None:
        now = self.clock()
        with self.cond:
            c = self._camera(b["cam"])
            if c is None:
                return
            c.beliefs_received += 1
            c.actions = b["actions"]
            t = c.trace
            if t is None or t.episode != b["episode"] or b["frame"] < t.first_frame + (t.frames[-1] if t.frames else 0):
                self._serial += 1
                c.previous = t
                t = c.trace = Trace(self._serial, b["episode"], b["frame"])
                f = c.episodes.get(b["episode"])
                if f is not None:
                    t.label, t.name = f.label, f.name
            if len(t.frames) < MAX_TRACE:
                t.frames.append(b["frame"] - t.first_frame)
                t.posteriors.append([round(p, 4) for p in b["posterior"]])
            else:
                t.truncated = True
            d = b.get("decision")
            if d:   # only the fields the check passed: a foreign field may be anything (NaN)
                d = {"action": d.get("action"), "probability": _finite(d.get("probability")),
                     "frame": d.get("frame")}
            if d and t.decision_frame is None and isinstance(d.get("frame"), int):
                t.decision_frame = d["frame"] - t.first_frame
                t.decision = d.get("action")
            c.belief = {"episode": b["episode"], "frame": b["frame"], "map_state": b["map_state"],
                        "n_states": len(b["state_posterior"]),
                        "state_posterior": [round(p, 3) for p in b["state_posterior"]],
                        "posterior": [round(p, 4) for p in b["posterior"]], "missing": b["missing"],
                        "n_processed": b.get("n_processed"), "decision": d}
            c.belief_rev += 1
            c.latencies.append((now, (b["t_publish_ns"] - b["t_capture_ns"]) / 1e6))
            self._changed()

    def on_decision(self, d: dict[str, Any]) -> None:
        with self.cond:
            c = self._camera(d["cam"])
            if c is None:
                return
            ident = (d["episode"], d["kind"], d["t_publish_ns"])
            if ident in c.decisions_seen:
                return
            c.decisions_seen.add(ident)
            if len(c.decisions_seen) > 4 * DECISIONS_KEPT:   # history and live may overlap: remember a few
                c.decisions_seen = {(x["episode"], x["kind"], x["t_publish_ns"]) for x in c.decisions}
                c.decisions_seen.add(ident)
            def note(f: EpisodeFacts) -> EpisodeFacts:
                f.set_label(d.get("label"), "decision")
                if d.get("action") is not None:
                    setattr(f, d["kind"], d["action"])
                return f

            facts = c.learn(d["episode"], note)
            label = facts.label
            first = d.get("first_frame")
            reason = d.get("reason")
            row = {"episode": d["episode"], "kind": d["kind"],
                   "reason": reason if isinstance(reason, str) else None,
                   "action": d.get("action"), "probability": _finite(d.get("probability")),
                   "frame": d.get("frame"),
                   "frame_in_episode": None if d.get("frame") is None or first is None else d["frame"] - first,
                   "latency_ms": _finite(d.get("latency_ms"), 2), "label": label,
                   "label_from": facts.label_from, "correct": _verdict(d.get("action"), label),
                   "name": facts.name, "t_publish_ns": d["t_publish_ns"]}
            c.decisions.append(row)
            for t in (c.trace, c.previous):
                if t is not None and t.episode == d["episode"]:
                    t.label = label or t.label
                    if d["kind"] == "early" and t.decision is None:
                        t.decision = d.get("action")
            c.decision_rev += 1
            self._changed()

    def _relabel(self, c: Camera, episode: str) -> None:
        """A label learnt after the decisions: their rows and the plot's traces say it now."""
        f = c.episodes[episode]
        for row in c.decisions:
            if row["episode"] == episode:
                row.update(label=f.label, label_from=f.label_from, correct=_verdict(row["action"], f.label),
                           name=f.name)
        for t in (c.trace, c.previous):
            if t is not None and t.episode == episode:
                t.label, t.name = f.label, f.name or t.name
        c.decision_rev += 1
        self._changed()

    def on_episode(self, cam: str, msg: dict[str, Any]) -> None:
        """A sender's episode ``start``/``end`` (``check_episode_msg``): its label and name."""
        with self.cond:
            c = self._camera(cam, shown=False)
            if c is None:
                return
            def note(f: EpisodeFacts) -> bool:
                named = msg.get("name") is not None and msg["name"] != f.name
                if named:
                    f.name = msg["name"]
                return f.set_label(msg.get("label"), "start") or named

            if c.learn(msg["episode"], note):
                self._relabel(c, msg["episode"])

    def on_outcome(self, cam: str, msg: dict[str, Any]) -> None:
        """The told outcome of an episode (``<prefix>/<cam>/outcome``): its true label."""
        with self.cond:
            c = self._camera(cam, shown=False)
            if c is None:
                return
            c.outcomes_received += 1
            if c.learn(msg["episode"], lambda f: f.set_label(msg["label"], "outcome")):
                self._relabel(c, msg["episode"])
            else:
                c.decision_rev += 1    # the count of outcomes changed
                self._changed()

    def on_preview(self, p: dict[str, Any]) -> None:
        with self.cond:
            c = self._camera(p["cam"])
            if c is None:
                return
            mime = "image/jpeg" if p["format"] == "jpeg" else "image/png"
            c.preview = {"seq": p["seq"], "src": f"data:{mime};base64," + base64.b64encode(p["image"]).decode(),
                         "size": p["size"], "frame_shape": p["frame_shape"], "points": p["points"],
                         "roi": p.get("roi"), "t_capture_ns": p["t_capture_ns"]}
            m = p.get("mask")
            if m is not None:   # bit-packed (wire.py); the page unpacks it
                c.preview["mask"] = {"size": m["size"], "layers": m["layers"],
                                     "bits": base64.b64encode(m["bits"]).decode()}
            c.preview_rev += 1
            self._changed()

    def on_status(self, st: dict[str, Any]) -> None:
        now = self.clock()
        with self.cond:
            c = self._camera(st["cam"])
            if c is None:
                return
            k = st["counters"]
            prev = c.status
            rates: dict[str, float | None] = {}
            if prev is not None and st["uptime_s"] > prev["uptime_s"]:
                dt = st["uptime_s"] - prev["uptime_s"]
                rates = {n: round(max(0, k[n] - prev["counters"].get(n, 0)) / dt, 1)
                         for n in ("received", "processed", "dropped", "bad")}
            while c.latencies and c.latencies[0][0] < now - LATENCY_WINDOW_S:
                c.latencies.popleft()
            lat = [ms for _, ms in c.latencies]
            c.actions = st.get("actions") or c.actions
            episode = st.get("episode")
            c.status = {"uptime_s": st["uptime_s"], "model_id": st["model_id"],
                        # when that daemon started, by this host's clock: a restart shows as a change
                        "started_ms": round(1e3 * (self.wall() - st["uptime_s"])),
                        "counters": {n: k.get(n) for n in (*wire.COUNTERS, "pending", "seq_gaps")},
                        "bad_reasons": _reasons(k.get("bad_reasons")),
                        "rates": rates, "p50_ms": _finite(_percentile(lat, 50), 2),
                        "p99_ms": _finite(_percentile(lat, 99), 2), "latency_n": len(lat),
                        # Fields the status check does not type: strings and integers only here.
                        "source": _str(_field(st.get("source"), "state")),
                        "episode": _str(_field(episode, "id")),
                        "label": _str(_field(episode, "label")),
                        "stride": _int(_field(st.get("config"), "stride")),
                        "method": _str(_field(st.get("config"), "method")),
                        "t": now}
            if isinstance(episode, dict) and isinstance(episode.get("id"), str):
                if c.learn(episode["id"], lambda f: f.set_label(_str(episode.get("label")), "status")):
                    self._relabel(c, episode["id"])
            c.status_rev += 1
            self._changed()

    # -- output (HTTP threads) ------------------------------------------------------------
    def wait(self, cursor: Cursor, timeout: float) -> bool:
        """Block until something changed since ``cursor`` (True) or ``timeout`` (False)."""
        with self.cond:
            return self.cond.wait_for(lambda: self.rev != cursor.rev, timeout)

    def update_since(self, cursor: Cursor) -> dict[str, Any] | None:
        """What changed since ``cursor`` (and advance it); None when nothing did."""
        with self.cond:
            if self.rev == cursor.rev:
                return None
            cursor.rev = self.rev
            out: dict[str, Any] = {}
            gone = [cam for cam in cursor.seen if cam not in self.cams or not self.cams[cam].shown]
            for cam in gone:
                del cursor.seen[cam]
            for cam, c in sorted(self.cams.items()):
                if not c.shown:
                    continue
                seen = cursor.seen.setdefault(cam, {})
                u: dict[str, Any] = {}
                if seen.get("alive") != c.alive_rev:
                    u["alive"] = c.alive
                if seen.get("belief") != c.belief_rev:
                    u["belief"] = c.belief
                    u["actions"] = c.actions
                    t = c.trace
                    if t is not None:
                        if seen.get("serial") != t.serial:
                            u["trace"] = {**t.head(), "reset": True, "frames": t.frames, "posteriors": t.posteriors}
                            if c.previous is not None:
                                p = c.previous
                                u["previous"] = {**p.head(), "frames": p.frames, "posteriors": p.posteriors}
                        else:
                            n = seen.get("n", 0)
                            u["trace"] = {**t.head(), "reset": False, "frames": t.frames[n:],
                                          "posteriors": t.posteriors[n:]}
                        seen["serial"], seen["n"] = t.serial, len(t.frames)
                if seen.get("decision") != c.decision_rev:
                    u["decisions"] = list(c.decisions)
                    u["tally"] = c.tally()
                    if c.trace is not None:   # labels learnt from decisions
                        u.setdefault("trace_head", c.trace.head())
                    if c.previous is not None:
                        u["previous_head"] = c.previous.head()
                if seen.get("preview") != c.preview_rev and c.preview is not None:
                    u["preview"] = c.preview
                if seen.get("status") != c.status_rev and c.status is not None:
                    u["status"] = {k: v for k, v in c.status.items() if k != "t"}
                seen.update(alive=c.alive_rev, belief=c.belief_rev, decision=c.decision_rev,
                            preview=c.preview_rev, status=c.status_rev)
                if u:
                    out[cam] = u
            update: dict[str, Any] = {"cams": out, "prefix": self.prefix, "bad": self.bad,
                                      "zenoh": {"linked": self.zenoh_linked, "endpoints": self.endpoints}}
            if gone:
                update["gone"] = gone
            if self.refused_cams:
                update["refused_cams"] = self.refused_cams
            return update

    def snapshot(self) -> dict[str, Any]:
        """The whole state as one JSON-able map (``/api/state``)."""
        return self.update_since(Cursor()) or {"cams": {}}

    def to_json(self, update: dict[str, Any]) -> str:
        """``update`` as JSON text, one camera at a time: a camera whose part cannot be JSON
        (a value no check foresaw) is left out and counted, the others are sent."""
        dumps = lambda x: json.dumps(x, separators=(",", ":"), allow_nan=False)  # noqa: E731
        parts = []
        for cam, u in update["cams"].items():
            try:
                parts.append(f"{dumps(cam)}:{dumps(u)}")
            except (ValueError, TypeError):
                with self.cond:
                    self.unshowable += 1
        rest = {k: v for k, v in update.items() if k != "cams"}
        rest["unshowable"] = self.unshowable
        return '{"cams":{' + ",".join(parts) + "}," + dumps(rest)[1:]

    def count_bad(self) -> None:
        with self.cond:
            self.bad += 1

    def on_link(self, linked: bool) -> None:
        """Whether the Zenoh session has a router or a peer to talk to now."""
        with self.cond:
            if linked != self.zenoh_linked:
                self.zenoh_linked = linked
                self._changed()


def _key_cam(key_expr: Any) -> str | None:
    """``<prefix>/<cam>/<what>`` -> cam."""
    parts = str(key_expr).split("/")
    return parts[-2] if len(parts) >= 2 else None


def _apply_checked(state: LiveState, check: Any, sample: Any, apply: Any, *, body_cam: bool) -> bool:
    """Check a sample and hand it to ``apply(cam, msg)``; False (a bad message) when the check
    fails, the body's ``cam`` is not the key's, or applying it raises: one camera's bad
    message must not end the Zenoh thread that serves every camera."""
    cam = _key_cam(sample.key_expr)
    try:
        msg = check(sample.payload.to_bytes())
        if cam is None or (body_cam and msg["cam"] != cam):
            return False
        apply(cam, msg)
        return True
    except Exception:  # noqa: BLE001 - counted as bad; the view serves on
        return False


class ViewSession:
    """The Zenoh side: subscribers, liveliness and the status poller, all into ``state``."""

    def __init__(self, session: Any, state: LiveState, period_s: float = STATUS_PERIOD_S) -> None:
        import zenoh
        from zenoh import ext

        self.session = session
        self.state = state
        self.period_s = period_s
        self.stop = threading.Event()
        prefix = state.prefix
        keys = [(wire.Keys.any_cam(prefix, w), w) for w in ("belief", "preview")]
        checks = {"belief": (wire.check_belief, state.on_belief),
                  "preview": (wire.check_preview, state.on_preview),
                  "decision": (wire.check_decision, state.on_decision)}

        def handler(what: str):
            check, apply = checks[what]

            def callback(sample: Any) -> None:
                # The camera is the key's: a message whose body names another is refused
                # (any publisher may put on any camera's key).
                if not _apply_checked(state, check, sample, lambda cam, msg: apply(msg), body_cam=True):
                    state.count_bad()
            return callback

        def by_key(check: Any, apply: Any):
            """Messages without a ``cam`` field (to the daemon): the camera from the key."""
            def callback(sample: Any) -> None:
                if not _apply_checked(state, check, sample, apply, body_cam=False):
                    state.count_bad()
            return callback

        self.entities = [session.declare_subscriber(k, handler(w)) for k, w in keys]
        self.entities += [
            session.declare_subscriber(wire.Keys.any_cam(prefix, "episode"),
                                       by_key(wire.check_episode_msg, state.on_episode)),
            session.declare_subscriber(wire.Keys.any_cam(prefix, "outcome"),
                                       by_key(wire.check_outcome, state.on_outcome)),
        ]
        self.entities.append(ext.declare_advanced_subscriber(
            session, wire.Keys.any_cam(prefix, "decision"), handler("decision"),
            history=ext.HistoryConfig(detect_late_publishers=True),
            recovery=ext.RecoveryConfig(heartbeat=True)))

        def on_token(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            if len(parts) >= 2:
                state.on_alive(parts[-2], sample.kind == zenoh.SampleKind.PUT)

        self.entities.append(session.liveliness().declare_subscriber(
            wire.Keys.any_cam(prefix, "alive"), on_token, history=True))
        self.poller = threading.Thread(target=self._poll, name="status-poll", daemon=True)
        self.poller.start()

    def _poll(self) -> None:
        key = wire.Keys.any_cam(self.state.prefix, "status")
        while not self.stop.is_set():
            t0 = time.monotonic()
            try:
                for reply in self.session.get(key, timeout=max(0.2, min(self.period_s, 2.0))):
                    if reply.ok is None:
                        continue
                    if not _apply_checked(self.state, wire.check_status, reply.ok,
                                          lambda cam, msg: self.state.on_status(msg), body_cam=True):
                        self.state.count_bad()
                self.state.forget_silent()
                info = self.session.info
                self.state.on_link(bool(list(info.routers_zid()) or list(info.peers_zid())))
            except Exception:  # noqa: BLE001 - a closing session; the loop ends with stop
                if self.stop.is_set():
                    return
            self.stop.wait(max(0.05, self.period_s - (time.monotonic() - t0)))

    def close(self) -> None:
        self.stop.set()
        self.poller.join(timeout=3.0)
        for e in self.entities:
            e.undeclare()


def _static(name: str) -> bytes:
    return resources.files("flexstate_clients").joinpath("static", name).read_bytes()


def host_allowed(header: str | None, names: set[str]) -> bool:
    """Whether a request's ``Host`` header names this view: an IP address (a page reached by
    its address cannot be a rebinding), ``localhost``, or one of ``names``. A name an
    attacker's DNS points at this host (DNS rebinding) is none of those."""
    if header is None:
        return True          # no browser sends a request without Host; curl and scripts may
    host = header.strip().lower()
    if host.startswith("["):
        host = host[1:].split("]", 1)[0]
    elif host.count(":") == 1:
        host = host.split(":", 1)[0]
    host = host.rstrip(".")
    if host == "localhost" or host.endswith(".localhost") or host in names:
        return True
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


class _BoundedServer(ThreadingHTTPServer):
    """A thread per connection, at most ``max_connections`` of them (1100 idle connections had
    made 1015 threads and left the page unreachable). When all are taken, a new connection
    closes the one that has been waiting longest for a request (an idle one: never a page's
    event stream or a request being answered) and takes its place; with none idle it is
    answered 503 and closed on the accepting thread."""

    daemon_threads = True
    request_queue_size = 128   # listen backlog: a burst of connects is not dropped to a 1 s SYN retry

    def __init__(self, address: tuple[str, int], handler: Any, max_connections: int) -> None:
        self.slots = threading.BoundedSemaphore(max_connections)
        self.idle: dict[Any, float] = {}     # connections waiting for their next request line
        self.idle_lock = threading.Lock()
        super().__init__(address, handler)

    def waiting(self, request: Any, idle: bool) -> None:
        with self.idle_lock:
            if idle:
                self.idle[request] = time.monotonic()
            else:
                self.idle.pop(request, None)

    def _evict_idle(self) -> bool:
        """Close the longest-idle connection (its thread's read ends, its slot comes back)."""
        with self.idle_lock:
            if not self.idle:
                return False
            oldest = min(self.idle, key=self.idle.__getitem__)
            del self.idle[oldest]
        try:
            oldest.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        return True

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.slots.acquire(blocking=False) and not (self._evict_idle() and self.slots.acquire(timeout=1.0)):
            body = b"flexstate view: too many connections, try again\n"
            try:
                request.setblocking(False)
                request.send(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
                             b"Retry-After: 1\r\nConnection: close\r\nContent-Length: "
                             + str(len(body)).encode() + b"\r\n\r\n" + body)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.waiting(request, False)
            self.slots.release()


def make_server(state: LiveState, host: str, port: int, *, stopping: threading.Event | None = None,
                title: str = "flexstate view", allow_hosts: list[str] | None = None,
                max_connections: int = MAX_CONNECTIONS, max_streams: int = MAX_STREAMS,
                idle_timeout_s: float = IDLE_TIMEOUT_S) -> ThreadingHTTPServer:
    """The HTTP server of the page (``serve_forever`` it; ``shutdown`` ends it). It answers
    requests whose Host is ``host``, ``allow_hosts``, this machine's name, localhost or an IP
    address (421 otherwise); at most ``max_connections`` at once, ``max_streams`` of them
    event streams; a connection that sends nothing for ``idle_timeout_s`` is closed."""
    stopping = stopping or threading.Event()
    pages = {path: (_static(name), ctype) for path, (name, ctype) in STATIC_FILES.items()}
    pages["/favicon.ico"] = pages["/favicon.svg"] = (FAVICON, "image/svg+xml")
    names = {h.lower().rstrip(".") for h in [host, socket.gethostname(), *(allow_hosts or [])] if h}
    streams = threading.BoundedSemaphore(max_streams)

    class Handler(BaseHTTPRequestHandler):
        server_version = "flexstate-view"
        protocol_version = "HTTP/1.1"
        timeout = idle_timeout_s     # the socket's: a read (or a write to a page that stopped reading)

        def log_message(self, format: str, *args: Any) -> None:   # noqa: A002 - the stdlib's name
            pass   # one line per request would drown the terminal; errors show on the page

        def handle_one_request(self) -> None:
            # Idle (evictable) from now until its request line has come.
            self.server.waiting(self.connection, True)   # type: ignore[attr-defined]
            super().handle_one_request()

        def parse_request(self) -> bool:
            self.server.waiting(self.connection, False)  # type: ignore[attr-defined]
            return super().parse_request()

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:   # noqa: N802 - the stdlib's name
            path = self.path.split("?", 1)[0]
            if not host_allowed(self.headers.get("Host"), names):
                shown = (self.headers.get("Host") or "")[:100]
                self.close_connection = True
                self._send(421, (f"flexstate view: Host {shown!r} is not a name this view answers to (it "
                                 f"answers to {', '.join(sorted(names | {'localhost'}))} and IP addresses; "
                                 "DNS rebinding guard); start it with --allow-host NAME to add one\n").encode(),
                           "text/plain; charset=utf-8")
                return
            if path in pages:
                body, ctype = pages[path]
                self._send(200, body, ctype)
            elif path == "/api/state":
                self._send(200, state.to_json(state.snapshot()).encode(), "application/json")
            elif path == "/events":
                if not streams.acquire(blocking=False):
                    self.close_connection = True
                    self._send(503, b"flexstate view: too many pages open, try again\n", "text/plain; charset=utf-8")
                    return
                try:
                    self._events()
                finally:
                    streams.release()
            else:
                self._send(404, b"not found\n", "text/plain; charset=utf-8")

        def _events(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.close_connection = True
            cursor = Cursor()
            try:
                self.wfile.write(b"retry: 1000\n\n")
                self.wfile.write(sse_event("hello", {"title": title, "prefix": state.prefix}))
                self.wfile.flush()
                last_beat = time.monotonic()
                while not stopping.is_set():
                    state.wait(cursor, timeout=1.0)
                    update = state.update_since(cursor)
                    if update is not None:
                        self.wfile.write(sse_event("update", state.to_json(update)))
                        self.wfile.flush()
                        last_beat = time.monotonic()
                    elif time.monotonic() - last_beat >= HEARTBEAT_S:
                        self.wfile.write(b": keep-alive\n\n")
                        self.wfile.flush()
                        last_beat = time.monotonic()
                    stopping.wait(1.0 / PUSH_HZ)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                return   # the page went away

    return _BoundedServer((host, port), Handler, max_connections)


def run(args: argparse.Namespace) -> int:
    import zenoh

    try:
        host, port = parse_http(args.http)
        cams = [wire.Keys(args.prefix, c).cam for c in args.cam or []]
        wire.Keys(args.prefix, wire.DEFAULT_CAM)   # validates the prefix
    except (ValueError, wire.WireError) as exc:
        print(f"flexstate view: error: {exc}", file=sys.stderr)
        return 2
    if not args.status_period > 0:
        print("flexstate view: error: --status-period must be > 0", file=sys.stderr)
        return 2
    if args.max_cams < 1:
        print(f"flexstate view: error: --max-cams {args.max_cams}: must be at least 1", file=sys.stderr)
        return 2
    state = LiveState(args.prefix, cams or None, max_cams=args.max_cams)
    state.endpoints = describe_endpoints(args)
    stopping = threading.Event()
    try:
        server = make_server(state, host, port, stopping=stopping, allow_hosts=args.allow_host)
    except OSError as exc:
        print(f"flexstate view: error: cannot serve on {host}:{port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(client_config(args))
    except zenoh.ZError as exc:
        server.server_close()
        reason = str(exc).split(" at /")[0].strip()
        print(f"flexstate view: error: {NoAnswerError(reason)} (towards {describe_endpoints(args)})",
              file=sys.stderr)
        return 3
    url_host = f"[{host}]" if ":" in host else host
    print(f"flexstate view: http://{url_host}:{server.server_address[1]}/ (Zenoh: {describe_endpoints(args)}, "
          f"prefix {args.prefix}, cameras {', '.join(cams) or 'every one alive'}); Ctrl-C ends it",
          file=sys.stderr, flush=True)
    with session:
        zs = ViewSession(session, state, args.status_period)
        http = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                                name="http", daemon=True)
        http.start()
        # SIGTERM ends it like Ctrl-C: the session must close (a process that exits with a
        # callback subscriber open hangs: docs/design.md, "Design reasons").
        previous = signal.signal(signal.SIGTERM, lambda *_: stopping.set())
        try:
            while http.is_alive() and not stopping.is_set():
                stopping.wait(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            stopping.set()
            server.shutdown()
            server.server_close()
            zs.close()
            signal.signal(signal.SIGTERM, previous)
    return 0
