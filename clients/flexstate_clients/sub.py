"""``flexstate sub``: a live view of the daemon's beliefs and decisions.

Text view: one line per belief (at most ``--max-rate`` lines a second per camera; at 1 kHz
a terminal cannot show every belief) with the per-action posteriors as bars, and every
decision as a highlighted line. ``--json``: every message as one JSON object per line, with
a ``topic`` field (``belief`` or ``decision``) added.

Decisions are received through an advanced subscriber asking for history, so a view started
after an early decision still shows it when the daemon keeps a decision cache.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from typing import Any, TextIO

from . import wire
from ._session import (
    NoAnswerError,
    add_client_arguments,
    decode,
    describe_endpoints,
    key_for,
    open_session,
)
from ._view import Style, format_belief, format_decision

__all__ = ["HELP", "add_arguments", "run", "View"]

HELP = "watch the daemon's beliefs and decisions live (text or --json lines)"

# Bounded hand-over from Zenoh's threads to the printing loop; when it is full, beliefs are
# skipped (and counted) rather than stalling Zenoh.
QUEUE_CAPACITY = 4096
DECISION_SLOTS = 256
# Undecodable messages shown on stderr before they are only counted.
SHOW_BAD = 5
# After the --count-th decision, keep showing what arrives for this long.
GRACE_S = 0.2
EXIT_NO_DAEMON = 3      # as when the session cannot be opened (and as replay and query)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--decisions-only", action="store_true",
                        help="show decisions only, no beliefs")
    parser.add_argument("--json", action="store_true",
                        help="print every message as a JSON line (adds a 'topic' field)")
    parser.add_argument("--max-rate", type=float, default=None, metavar="HZ",
                        help="belief lines per second and camera; 0 = every belief "
                             "(default: 20 in the text view, 0 with --json)")
    parser.add_argument("--count", type=int, default=None, metavar="N",
                        help=f"exit after N decisions (and what arrives in the next {GRACE_S:g} s)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="exit after S seconds")
    parser.add_argument("--no-history", action="store_true",
                        help="do not ask for decisions published before the view started")
    parser.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                        help="say so when no daemon is alive there after S seconds (default: 5); the view "
                             "goes on waiting, and exits 3 if none ever was")
    color = parser.add_mutually_exclusive_group()
    color.add_argument("--color", dest="color", action="store_true", default=None,
                       help="colour even when the output is not a terminal")
    color.add_argument("--no-color", dest="color", action="store_false",
                       help="never colour")
    add_client_arguments(parser, any_cam=True)


class View:
    """Turns decoded messages into output lines, throttling beliefs per camera."""

    def __init__(self, out: TextIO, *, as_json: bool, max_rate: float, style: Style,
                 decisions_only: bool = False) -> None:
        self.out = out
        self.as_json = as_json
        self.min_interval = 1.0 / max_rate if max_rate > 0 else 0.0
        self.style = style
        self.decisions_only = decisions_only
        self.last_shown: dict[str, float] = {}
        self.beliefs = 0
        self.decisions = 0
        self.shown_beliefs = 0
        self.seen_decisions: set[tuple[Any, ...]] = set()

    def belief(self, msg: dict[str, Any], now: float) -> None:
        self.beliefs += 1
        if self.decisions_only:
            return
        cam = str(msg.get("cam"))
        if self.min_interval and now - self.last_shown.get(cam, -1e9) < self.min_interval:
            return
        self.last_shown[cam] = now
        self.shown_beliefs += 1
        self._write("belief", msg, format_belief)

    def decision(self, msg: dict[str, Any]) -> bool:
        """Show a decision once (history and live delivery may overlap); True if new."""
        ident = (msg.get("cam"), msg.get("episode"), msg.get("kind"), msg.get("t_publish_ns"))
        if ident in self.seen_decisions:
            return False
        self.seen_decisions.add(ident)
        self.decisions += 1
        self._write("decision", msg, format_decision)
        return True

    def _write(self, topic: str, msg: dict[str, Any], fmt: Any) -> None:
        if self.as_json:
            line = json.dumps({"topic": topic, **msg}, default=str)
        else:
            line = fmt(msg, self.style)
        self.out.write(line + "\n")
        self.out.flush()


def run(args: argparse.Namespace) -> int:
    import zenoh
    from zenoh import ext

    max_rate = args.max_rate if args.max_rate is not None else (0.0 if args.json else 20.0)
    if max_rate < 0 or (args.count is not None and args.count <= 0) or (
            args.duration is not None and args.duration <= 0):
        print("flexstate sub: error: --max-rate must be >= 0, --count and --duration > 0",
              file=sys.stderr)
        return 2
    view = View(sys.stdout, as_json=args.json, max_rate=max_rate,
                style=Style.for_stream(sys.stdout, args.color), decisions_only=args.decisions_only)
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=QUEUE_CAPACITY)
    skipped = {"belief": 0, "decision": 0}

    def handover(topic: str):
        # Beliefs leave the last slots free, so a flood of them never crowds out a decision.
        limit = QUEUE_CAPACITY - DECISION_SLOTS if topic == "belief" else QUEUE_CAPACITY

        def callback(sample: Any) -> None:
            if inbox.qsize() >= limit:
                skipped[topic] += 1
                return
            try:
                inbox.put_nowait((topic, sample.payload.to_bytes()))
            except queue.Full:
                skipped[topic] += 1
        return callback

    deadline = time.monotonic() + args.duration if args.duration else None
    bad = 0
    try:
        session = open_session(args)
    except NoAnswerError as exc:
        print(f"flexstate sub: error: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    with session:
        # A daemon announces itself with its liveliness token: with none there (a wrong -e,
        # --prefix or --cam) the view would wait in silence and end with "0 beliefs".
        alive = threading.Event()

        def on_alive(sample: Any) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.set()

        alive_sub = session.liveliness().declare_subscriber(key_for(args, "alive"), on_alive, history=True)
        warn_at = time.monotonic() + args.connect_timeout
        warned = False
        history = None if args.no_history else ext.HistoryConfig(detect_late_publishers=True)
        # Decisions travel with congestion control DROP; the recovery fetches a lost one
        # again from the daemon's cache (it announces its last sample with heartbeats).
        subs = [ext.declare_advanced_subscriber(session, key_for(args, "decision"),
                                                handover("decision"), history=history,
                                                recovery=ext.RecoveryConfig(heartbeat=True))]
        if not args.decisions_only:
            subs.append(session.declare_subscriber(key_for(args, "belief"), handover("belief")))
        try:
            while deadline is None or time.monotonic() < deadline:
                if not warned and not alive.is_set() and time.monotonic() >= warn_at:
                    warned = True
                    print(f"flexstate sub: no daemon alive on {key_for(args, 'alive')} after "
                          f"{args.connect_timeout:g} s (looked at {describe_endpoints(args)}); is `flexstate "
                          "serve` running there with the same --prefix and --cam? (still listening)",
                          file=sys.stderr, flush=True)
                timeout = 0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))
                try:
                    topic, payload = inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                schema = wire.SCHEMA_BELIEF if topic == "belief" else wire.SCHEMA_DECISION
                try:
                    msg = decode(payload, schema)
                except wire.WireError as exc:
                    bad += 1
                    if bad <= SHOW_BAD:
                        more = "; further ones are only counted" if bad == SHOW_BAD else ""
                        print(f"flexstate sub: skipped a message: {exc}{more}", file=sys.stderr)
                    continue
                if topic == "belief":
                    view.belief(msg, time.monotonic())
                elif view.decision(msg) and args.count and view.decisions == args.count:
                    # Beliefs and decisions come through different subscribers (threads):
                    # the beliefs up to the last decision may still be on their way.
                    deadline = min(deadline or float("inf"), time.monotonic() + GRACE_S)
        except KeyboardInterrupt:
            pass  # Ctrl-C is how a live view normally ends
        finally:
            for s in subs:
                s.undeclare()
            alive_sub.undeclare()
    nobody = not alive.is_set() and not view.beliefs and not view.decisions
    if not args.json:
        n_skipped = skipped["belief"] + skipped["decision"]
        extra = f", {n_skipped} skipped (the view fell behind)" if n_skipped else ""
        extra += f", {bad} undecodable" if bad else ""
        extra += f"; no daemon was alive at {describe_endpoints(args)}" if nobody else ""
        print(f"flexstate sub: {view.beliefs} beliefs, {view.decisions} decisions{extra}",
              file=sys.stderr)
    return EXIT_NO_DAEMON if nobody else 0
