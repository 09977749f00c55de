"""The live view's Zenoh side: subscriptions, liveliness and the status poller, into the state.

One Zenoh session subscribes to ``<prefix>/*/belief``, ``/decision`` (an advanced subscriber
asking for the history, as ``flexstate sub``), ``/preview``, the ``alive`` liveliness tokens,
and, for the labels that say whether a decision was right, ``/episode`` (a sender's ``start``
may carry the label and the sequence's name) and ``/outcome`` (the told outcome of an episode,
sent to the daemon for on-line learning, here only read); it asks every camera's ``status``
queryable once a second. Each sample is checked (``wire.py``) and becomes one ``LiveState``
call; a sample that fails is counted as bad.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from .. import wire
from .state import LiveState

__all__ = ["ViewSession", "STATUS_PERIOD_S"]

STATUS_PERIOD_S = 1.0     # status queries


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
