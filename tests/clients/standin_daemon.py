"""A small stand-in for ``flexstate serve`` that speaks wire.py over a real Zenoh session.

The client tests that need to know the daemon's answers in advance use it (``sub``'s
drawing of exact bars, ``replay``'s accounting of rejected frames and of final decisions lost
on a lossy link); the rest use the real daemon with the tiny model (``tests/conftest.py``:
``daemon``, ``daemon_factory``). It listens on an explicit loopback endpoint, takes frames and episode messages, keeps the status counters
the daemon keeps, publishes a belief per processed frame and the decisions, and answers the
``belief`` and ``status`` queryables. Its "model" is trivial on purpose and known to the
tests: the posterior of ``actions[0]`` is the mean grey level / 255 of the frame, and the
early decision fires at the ``decide_at``-th processed frame for the more probable action.
"""

from __future__ import annotations

import json
import threading
import time
import zlib
from typing import Any

import numpy as np
import zenoh
from zenoh import ext

from flexstate_clients import wire
from flexstate_clients.zenoh_args import free_port


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port nobody listens on right now."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer_config(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


class StandInDaemon:
    def __init__(self, endpoint: str, *, cam: str = wire.DEFAULT_CAM, prefix: str = wire.DEFAULT_PREFIX,
                 actions: tuple[str, ...] = ("fold_ok", "fold_fail"), stride: int = 1,
                 decide_at: int = 5, reject_every: int = 0, finals_by_query_only: bool = False
                 ) -> None:
        self.endpoint = endpoint
        self.keys = wire.Keys(prefix, cam)
        self.actions = actions
        self.stride = stride
        self.decide_at = decide_at
        self.reject_every = reject_every  # count every n-th frame as bad (0: never)
        # Play a lossy link: final decisions are not published, only kept for the queryable.
        self.finals_by_query_only = finals_by_query_only
        self.lock = threading.Lock()
        self.counters = dict.fromkeys(
            ("received", "decimated", "dropped", "bad", "processed", "published",
             "outside_episode", "episodes", "decisions", "control_rejected"), 0)
        self.frames: list[dict[str, Any]] = []      # metadata of every accepted frame
        self.control: list[dict[str, Any]] = []     # every episode message, in order
        self.decisions: list[dict[str, Any]] = []   # every decision published
        self.episode: dict[str, Any] | None = None
        self.latest_belief: dict[str, Any] | None = None
        self.t0 = time.monotonic()

    def __enter__(self) -> StandInDaemon:
        conf = peer_config(listen=self.endpoint)
        conf.insert_json5("timestamping/enabled", "true")  # the decision cache needs it
        self.session = zenoh.open(conf)
        s, k = self.session, self.keys
        enc = lambda schema: zenoh.Encoding("application/msgpack").with_schema(schema)  # noqa: E731
        self.belief_pub = s.declare_publisher(k.belief, encoding=enc(wire.SCHEMA_BELIEF),
                                              congestion_control=zenoh.CongestionControl.DROP)
        # Decisions with a cache, so a subscriber asking for history gets the recent ones.
        self.decision_pub = ext.declare_advanced_publisher(
            s, k.decision, encoding=enc(wire.SCHEMA_DECISION), cache=ext.CacheConfig(max_samples=16),
            publisher_detection=True)
        self.entities = [
            # Direct callbacks (on Zenoh's network thread): with the default indirect ones each
            # subscriber has its own Python thread and frames may overtake episode messages.
            s.declare_subscriber(k.frames, zenoh.handlers.Callback(self._on_frame, indirect=False)),
            s.declare_subscriber(k.episode, zenoh.handlers.Callback(self._on_episode,
                                                                    indirect=False)),
            s.declare_queryable(k.status, self._on_status),
            s.declare_queryable(k.belief, self._on_belief_query),
            s.declare_queryable(k.decision, self._on_decision_query),
        ]
        return self

    def __exit__(self, *exc: Any) -> None:
        for e in [*self.entities, self.belief_pub, self.decision_pub]:
            e.undeclare()
        self.session.close()

    # -- inputs ------------------------------------------------------------------------------
    def _on_frame(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.counters["received"] += 1
            try:
                meta = wire.check_frame_meta(att, len(payload))
            except wire.WireError:
                self.counters["bad"] += 1
                return
            if self.reject_every and self.counters["received"] % self.reject_every == 0:
                self.counters["bad"] += 1
                return
            ep = self.episode
            if ep is None:
                self.counters["outside_episode"] += 1
                return
            ep["n"] += 1
            self.frames.append({**meta, "episode": ep["episode"], "crc": zlib.crc32(payload)})
            if (ep["n"] - 1) % self.stride:
                self.counters["decimated"] += 1
                return
            self.counters["processed"] += 1
            mean = float(np.frombuffer(payload, np.uint8).mean()) / 255.0
            post = [mean, 1.0 - mean]
            ep["processed"] += 1
            ep["last_post"] = post
            ep["last_frame"] = ep["n"] - 1
            ep["last_capture"] = meta["t_capture_ns"]
            if ep["decision"] is None and ep["processed"] >= self.decide_at:
                ep["decision"] = self._decide(ep, "early")
            belief = {"v": wire.VERSION, "cam": self.keys.cam, "episode": ep["episode"],
                      "frame": ep["n"] - 1, "seq": meta["seq"], "t_capture_ns": meta["t_capture_ns"],
                      "t_publish_ns": time.time_ns(), "missing": False, "map_state": 0,
                      "state_posterior": [1.0], "actions": list(self.actions),
                      "log_likelihood": [float(np.log(max(p, 1e-12))) for p in post],
                      "posterior": post,
                      "decision": None if ep["decision"] is None else {
                          k: ep["decision"][k] for k in ("action", "probability", "frame")}}
            self.latest_belief = belief
            self.counters["published"] += 1
        self.belief_pub.put(wire.pack(belief))

    def _decide(self, ep: dict[str, Any], kind: str) -> dict[str, Any]:
        post = ep["last_post"] or [0.5, 0.5]
        i = int(np.argmax(post))
        now = time.time_ns()
        msg = {"v": wire.VERSION, "cam": self.keys.cam, "episode": ep["episode"], "kind": kind,
               "action": self.actions[i], "probability": post[i],
               "posterior": dict(zip(self.actions, post, strict=True)), "frame": ep["last_frame"],
               "n_processed": ep["processed"], "t_capture_ns": ep["last_capture"] or now,
               "t_publish_ns": now, "latency_ms": (now - (ep["last_capture"] or now)) / 1e6}
        if ep.get("label") is not None:
            msg["label"] = ep["label"]
        self.counters["decisions"] += 1
        self.decisions.append(msg)
        if not (kind == "final" and self.finals_by_query_only):
            self.decision_pub.put(wire.pack(msg))
        return msg

    def _on_episode(self, sample: zenoh.Sample) -> None:
        with self.lock:
            try:
                msg = wire.check_episode_msg(sample.payload.to_bytes())
            except wire.WireError:
                self.counters["control_rejected"] += 1
                return
            self.control.append(msg)
            if msg["kind"] == "start":
                self.counters["episodes"] += 1
                self.episode = {"episode": msg["episode"], "label": msg.get("label"), "n": 0,
                                "processed": 0, "decision": None, "last_post": None,
                                "last_frame": None, "last_capture": None}
            elif self.episode is not None and self.episode["episode"] == msg["episode"]:
                self._decide(self.episode, "final")
                self.episode = None
            else:
                self.counters["control_rejected"] += 1

    # -- queryables --------------------------------------------------------------------------
    def _on_status(self, query: zenoh.Query) -> None:
        with self.lock:
            msg = {"v": wire.VERSION, "cam": self.keys.cam, "uptime_s": time.monotonic() - self.t0,
                   "model_id": "standin", "actions": list(self.actions),
                   "config": {"stride": self.stride}, "source": "zenoh",
                   "episode": None if self.episode is None else self.episode["episode"],
                   "counters": dict(self.counters)}
        query.reply(self.keys.status, wire.pack(msg))

    def _on_decision_query(self, query: zenoh.Query) -> None:
        with self.lock:
            recent = list(self.decisions[-16:])
        for msg in recent:
            query.reply(self.keys.decision, wire.pack(msg))

    def _on_belief_query(self, query: zenoh.Query) -> None:
        with self.lock:
            belief = self.latest_belief
        if belief is None:
            query.reply_err(b"no belief yet")
        else:
            query.reply(self.keys.belief, wire.pack(belief))


def wait_until(predicate: Any, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def send_episode(session: zenoh.Session, keys: wire.Keys, episode: str, frames: np.ndarray,
                 label: str | None = None, seq0: int = 0) -> None:
    """Play the camera: an episode start, the frames, the end (no pacing)."""
    frames_pub = session.declare_publisher(keys.frames)
    episode_pub = session.declare_publisher(keys.episode)
    wait_until(lambda: frames_pub.matching_status.matching and episode_pub.matching_status.matching,
               what="the daemon's subscribers")
    episode_pub.put(wire.episode_msg("start", episode, time.time_ns(), label))
    h, w = frames.shape[1:]
    for i, f in enumerate(frames):
        frames_pub.put(f.tobytes(), attachment=wire.frame_meta(seq0 + i, time.time_ns(), h, w))
    episode_pub.put(wire.episode_msg("end", episode, time.time_ns(), label))
    frames_pub.undeclare()
    episode_pub.undeclare()
