"""``flexstate view``: a live web page of every camera the daemon serves.

This process subscribes over Zenoh to every camera's beliefs, decisions, previews, status,
episode and outcome messages, keeps what the page shows, and serves the page with its
updates as Server-Sent Events. By idea:

- ``state.py``: the state reducer, ``LiveState`` (per camera; what each message does to it);
  pure: no sockets, no threads, no Zenoh.
- ``bus.py``: the Zenoh side, ``ViewSession`` (subscriptions, liveliness, the status poller),
  turning samples into ``LiveState`` calls.
- ``server.py``: the HTTP server, ``make_server`` (the page, ``/api/state``, ``/events``; the
  Host, connection, stream and idle guards).
- here: the command (``HELP``, ``add_arguments``, ``run``), which wires the three together.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from .. import wire
from .._session import NoAnswerError, client_config, describe_endpoints
from ..zenoh_args import add_zenoh_arguments, zenoh_reason
from .bus import STATUS_PERIOD_S, ViewSession
from .server import make_server, sse_event
from .state import FORGET_S, MAX_CAMS, Cursor, LiveState

__all__ = ["HELP", "add_arguments", "run", "LiveState", "Cursor", "sse_event", "make_server",
           "parse_http", "ViewSession"]

HELP = ("a live web page: each camera's frames with key points and the model's mask, beliefs, "
        "decisions (right or wrong where the label is known) and status")

DEFAULT_HTTP = "127.0.0.1:8080"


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
        reason = zenoh_reason(exc)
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
