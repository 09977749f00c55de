"""``flexstate query belief|status``: one answer from the daemon's queryables, as JSON.

Exit codes: 0 answered; 3 no daemon answered within ``--timeout``; 2 other errors (bad flags,
an error reply, an undecodable answer). With ``--cam '*'`` every camera answers, one JSON
object per line.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from flexstate.errors import FlexstateError

from . import wire
from ._session import (
    NoAnswerError,
    add_client_arguments,
    describe_endpoints,
    key_for,
    open_session,
    query_all,
    query_one,
)

__all__ = ["HELP", "EXIT_NO_ANSWER", "add_arguments", "run"]

HELP = "ask a running daemon for its latest belief or its status, printed as JSON"

EXIT_NO_ANSWER = 3

_SCHEMAS = {"belief": wire.SCHEMA_BELIEF, "status": wire.SCHEMA_STATUS}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=sorted(_SCHEMAS), help="which queryable to ask")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="seconds to wait for an answer (default: 3)")
    parser.add_argument("--compact", action="store_true",
                        help="one line of JSON instead of an indented document")
    add_client_arguments(parser, any_cam=True)


def _dump(msg: dict[str, Any], compact: bool) -> str:
    return json.dumps(msg, indent=None if compact else 2, sort_keys=False, default=str)


def _why_no_belief(session: Any, args: argparse.Namespace) -> str | None:
    """A daemon that is up but has processed no frame has no belief to give: say so,
    rather than "no daemon answered"."""
    if args.what != "belief":
        return None
    try:
        status = query_one(session, key_for(args, "status"), 1.0, wire.SCHEMA_STATUS)
    except (NoAnswerError, FlexstateError):
        return None
    processed = status.get("counters", {}).get("processed")
    return (f"the daemon for {status.get('cam')} is up (model {status.get('model_id')}) but has "
            f"no belief to give yet ({processed} frames processed); send it frames first")


def run(args: argparse.Namespace) -> int:
    if args.timeout <= 0:
        print("flexstate query: error: --timeout must be positive", file=sys.stderr)
        return 2
    key = key_for(args, args.what)
    schema = _SCHEMAS[args.what]
    try:
        session = open_session(args)
    except NoAnswerError as exc:
        print(f"flexstate query: error: {exc}", file=sys.stderr)
        return EXIT_NO_ANSWER
    with session:
        try:
            if args.cam == "*":
                # One round to collect every camera (after waiting for at least one).
                first = query_one(session, key, args.timeout, schema, describe_endpoints(args))
                answers = [m for _, m in query_all(session, key, min(args.timeout, 1.0), schema)]
                msgs = answers or [first]
                for msg in sorted(msgs, key=lambda m: str(m.get("cam"))):
                    print(_dump(msg, compact=True))
                return 0
            msg = query_one(session, key, args.timeout, schema, describe_endpoints(args))
        except NoAnswerError as exc:
            print(f"flexstate query: error: {_why_no_belief(session, args) or exc}",
                  file=sys.stderr)
            return EXIT_NO_ANSWER
    print(_dump(msg, args.compact))
    return 0
