"""Helpers every client shares: target flags, session opening, queries with a timeout.

Nothing here imports OpenCV or scikit-learn; ``zenoh`` itself is imported inside the
functions so that ``flexstate --help`` stays fast.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from flexstate.errors import FlexstateError

from . import wire
from .zenoh_args import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_config, zenoh_reason

__all__ = [
    "NoAnswerError",
    "add_target_arguments",
    "add_client_arguments",
    "keys_from_args",
    "key_for",
    "client_config",
    "open_session",
    "describe_endpoints",
    "encoding",
    "decode",
    "decode_sample",
    "query_all",
    "query_one",
    "wait_matching",
]


_VALIDATORS = {wire.SCHEMA_BELIEF: wire.check_belief, wire.SCHEMA_DECISION: wire.check_decision,
               wire.SCHEMA_STATUS: wire.check_status, wire.SCHEMA_EPISODE: wire.check_episode_msg}


class NoAnswerError(FlexstateError, TimeoutError):
    """No daemon answered a query (or matched a publisher) within the timeout."""


def add_target_arguments(parser: argparse.ArgumentParser, *, any_cam: bool = False) -> None:
    """``--prefix`` and ``--cam``; with ``any_cam`` the camera may be ``*`` (every camera)."""
    parser.add_argument("--prefix", default=wire.DEFAULT_PREFIX,
                        help=f"key expression prefix (default: {wire.DEFAULT_PREFIX})")
    extra = "; '*' for every camera" if any_cam else ""
    parser.add_argument("--cam", default=wire.DEFAULT_CAM,
                        help=f"camera id (default: {wire.DEFAULT_CAM}{extra})")


def add_client_arguments(parser: argparse.ArgumentParser, *, any_cam: bool = False) -> None:
    """The target flags plus the standard Zenoh flags."""
    add_target_arguments(parser, any_cam=any_cam)
    add_zenoh_arguments(parser)


def keys_from_args(args: argparse.Namespace) -> wire.Keys:
    """Keys for ``--prefix``/``--cam``; a bad value raises WireError (a FlexstateError: the
    command line shows it as one line)."""
    return wire.Keys(args.prefix, args.cam)


def key_for(args: argparse.Namespace, what: str) -> str:
    """``<prefix>/<cam>/<what>``, where ``--cam '*'`` means every camera."""
    if args.cam == "*":
        wire.Keys(args.prefix, wire.DEFAULT_CAM)  # validates the prefix
        return wire.Keys.any_cam(args.prefix, what)
    return getattr(keys_from_args(args), what)


def client_config(args: argparse.Namespace):
    """The session configuration of a client (connects to the daemon's endpoint by default);
    ConfigError naming the flag when one is wrong."""
    return zenoh_config(args, role="client")


def open_session(args: argparse.Namespace, timeout: float = 0.0):
    """``zenoh.open`` with the client's configuration (use it in a ``with``).

    In client mode Zenoh fails at once when no router answers; this retries for ``timeout``
    seconds (a router or daemon that is still starting), then raises NoAnswerError."""
    import zenoh

    conf = client_config(args)
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                reason = zenoh_reason(exc)
                raise NoAnswerError(f"cannot open a Zenoh session towards "
                                    f"{describe_endpoints(args)}: {reason}") from None
            time.sleep(0.5)


def describe_endpoints(args: argparse.Namespace) -> str:
    """Where the client looks for the daemon, for error messages."""
    if getattr(args, "connect", None):
        return ", ".join(args.connect)
    if getattr(args, "zenoh_config", None):
        return f"the endpoints of {args.zenoh_config}"
    if getattr(args, "listen", None):
        return "peers connecting to " + ", ".join(args.listen)
    return DEFAULT_ENDPOINT


def encoding(schema: str, mime: str = "application/msgpack"):
    """``mime`` with the schema name: how every flexstate message travels (frames use
    ``application/octet-stream``)."""
    import zenoh

    if mime == wire.MSGPACK_ENCODING:
        return zenoh.Encoding(wire.encoding_for(schema))
    return zenoh.Encoding(mime).with_schema(schema)


def decode(payload: bytes, schema: str) -> dict[str, Any]:
    """A message checked against the contract (wire's validator for the schema, where there
    is one); WireError when it does not follow it."""
    check = _VALIDATORS.get(schema)
    return check(payload) if check is not None else wire.unpack(payload, schema)


def decode_sample(sample: Any, schema: str) -> dict[str, Any]:
    """The checked message of a sample or reply (WireError when it is not one)."""
    return decode(sample.payload.to_bytes(), schema)


def query_all(session: Any, key: str, timeout: float, schema: str) -> list[tuple[str, dict[str, Any]]]:
    """Every answer to ``get(key)`` within ``timeout`` seconds as ``(key, message)`` pairs.

    Error replies and undecodable answers raise FlexstateError: they mean a daemon is there
    but something is wrong, which the user must see.
    """
    answers: list[tuple[str, dict[str, Any]]] = []
    for reply in session.get(key, timeout=timeout):
        if reply.ok is None:
            err = reply.err.payload.to_bytes().decode("utf-8", "replace") if reply.err else "?"
            raise FlexstateError(f"{key}: the daemon answered with an error: {err}")
        try:
            answers.append((str(reply.ok.key_expr), decode_sample(reply.ok, schema)))
        except wire.WireError as exc:
            raise wire.WireError(f"{key}: {exc}") from None   # which key answered
    return answers


def query_one(session: Any, key: str, timeout: float, schema: str, where: str = "") -> dict[str, Any]:
    """The first answer to ``get(key)``; NoAnswerError when nobody answers in time."""
    deadline = time.monotonic() + timeout
    # A freshly opened peer may not have its route to the daemon yet: ask again until the
    # deadline rather than failing on the first empty round.
    while True:
        remaining = deadline - time.monotonic()
        answers = query_all(session, key, max(0.05, min(remaining, 1.0)), schema)
        if answers:
            return answers[0][1]
        if time.monotonic() >= deadline:
            raise NoAnswerError(
                f"no daemon answered on {key} within {timeout:g} s (looked at "
                f"{where or 'the configured endpoints'}); is `flexstate serve` running there "
                "with the same --prefix and --cam?")
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


def wait_matching(publisher: Any, timeout: float, what: str) -> None:
    """Block until some subscriber matches ``publisher``; NoAnswerError after ``timeout``."""
    deadline = time.monotonic() + timeout
    # matching_status is a MatchingStatus object (always truthy); read .matching.
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            raise NoAnswerError(f"nobody subscribes to {publisher.key_expr} after {timeout:g} s: "
                                f"{what}")
        time.sleep(0.01)
