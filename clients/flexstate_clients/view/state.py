"""The live view's state reducer: the per-camera state and what each message does to it.

``LiveState`` holds everything the page shows, per camera (``Camera``: the belief, the plot's
traces, the decisions and the tally of right and wrong, the preview, the status); each
``on_*`` method is one checked message applied to it. One lock and a revision counter let the
Zenoh threads write while the HTTP threads read what changed since their ``Cursor``. No
sockets, no threads of its own, no Zenoh: the messages come in as the dicts ``wire.py``'s
checks return, so a test feeds it directly.
"""

from __future__ import annotations

import base64
import json
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

from .. import wire

__all__ = ["LiveState", "Camera", "Cursor", "Trace", "EpisodeFacts", "MAX_TRACE", "DECISIONS_KEPT",
           "LATENCY_WINDOW_S", "EPISODES_KEPT", "MAX_CAMS", "FORGET_S"]

MAX_TRACE = 20_000        # beliefs kept per episode for the plot (a 20 s episode at 1 kHz)
DECISIONS_KEPT = 12
LATENCY_WINDOW_S = 5.0    # p99 over the beliefs of the last few seconds
EPISODES_KEPT = 5_000     # per camera: labels, names and decisions of this many episodes (the tally)
MAX_CAMS = 64             # cameras this view keeps (each costs its traces and tally): --max-cams
FORGET_S = 600.0          # a camera offline and silent this long leaves the page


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
