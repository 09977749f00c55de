"""The standard Zenoh flags, shared by the daemon and every client (as in zenoh-python's
``examples/common/common.py``), and the session configuration built from them.

Embedded default (no flag given): peer mode listening on ``tcp/127.0.0.1:7447``, multicast
scouting off, so the daemon and a client on the same machine find each other without a
router and without touching the network. A client connects to that endpoint by default.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import socket
from pathlib import Path
from typing import Any

from flexstate.errors import ConfigError

__all__ = ["DEFAULT_ENDPOINT", "add_zenoh_arguments", "free_port", "port_is_free", "zenoh_config",
           "zenoh_reason"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", "-m", choices=["peer", "client", "router"], default=None,
                   help="Zenoh session mode (default: peer)")
    g.add_argument("--connect", "-e", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("--zenoh-config", "-c", dest="zenoh_config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 configuration file; the flags above override it")
    g.add_argument("--cfg", action="append", default=None, metavar="KEY:VALUE",
                   help="one Zenoh config entry as KEY:JSON5VALUE, e.g. "
                        "'scouting/multicast/enabled:true' (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true", default=False,
                   help="enable multicast scouting (off by default: explicit endpoints only)")


def zenoh_config(args: argparse.Namespace | None = None, *, role: str = "client",
                 **overrides: Any):
    """Build a ``zenoh.Config`` from the parsed flags.

    role="server" (the daemon) listens on DEFAULT_ENDPOINT when neither --listen nor
    --connect is given; role="client" connects to it. ``overrides`` (mode, connect,
    listen) take the place of flags for programmatic use.
    """
    import zenoh

    def opt(name: str) -> Any:
        if name in overrides:
            return overrides[name]
        return getattr(args, name, None) if args is not None else None

    def insert(key: str, value: str, flag: str) -> None:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise ConfigError(f"{flag}: {zenoh_reason(exc)}") from None

    path = opt("zenoh_config")
    try:
        conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError(f"--zenoh-config {path}: {zenoh_reason(exc)}") from None
    mode, connect, listen = opt("mode"), opt("connect"), opt("listen")
    if not path or mode:
        insert("mode", json.dumps(mode or "peer"), f"--mode {mode}")
    if not path and not connect and not listen:
        if role == "server":
            listen = [DEFAULT_ENDPOINT]
        else:
            connect = [DEFAULT_ENDPOINT]
    if connect:
        insert("connect/endpoints", json.dumps(list(connect)), f"--connect {' '.join(connect)}")
    if listen:
        insert("listen/endpoints", json.dumps(list(listen)), f"--listen {' '.join(listen)}")
    if not opt("multicast_scouting") and not path:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for entry in opt("cfg") or []:
        key, sep, value = entry.partition(":")
        if not sep:
            raise ConfigError(f"--cfg {entry!r}: expected KEY:VALUE")
        insert(key, value, f"--cfg {entry!r}")
    return conf


def zenoh_reason(exc: BaseException) -> str:
    """One line of a Zenoh error: its message without the Rust source location and the
    JSON5 parser's picture of the input (``Json5Err(Message { msg: "..." })`` -> the msg).
    The one place a Zenoh error is cleaned for a user (the daemon, the router, the clients)."""
    text = re.sub(r"\s+at \S+\.rs:\d+(?::\d+)?\.?", "", str(exc))
    m = re.search(r'(?:msg: |Str\()"((?:[^"\\]|\\.)*)"', text)
    if m:
        text = m.group(1).replace("\\n", "\n").replace('\\"', '"')
    lines = [ln.split(" at /")[0].strip(" |=") for ln in text.splitlines()]
    lines = [ln for ln in lines if ln.strip("^-> 0123456789:")]
    return lines[-1] if lines else text.split(" at /")[0].strip()


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default; other kernels use 49152-65535, also inside


_handed_out: set[int] = set()   # ports this process already gave someone, not bound yet maybe


def free_port(host: str = "127.0.0.1", *, tries: int = 200) -> int:
    """A TCP port on ``host`` that nobody holds now, chosen outside the kernel's ephemeral range.

    Why not bind port 0: the kernel then hands out an ephemeral port, the same pool it draws
    the local ports of outgoing connections from. Between choosing the port and the daemon
    binding it, any connection on the machine may take it -- even the client that is
    retrying to reach the not-yet-listening daemon (a TCP self-connect on loopback). Ports
    outside the ephemeral range are only ever taken by an explicit bind. A port is never
    handed out twice by one process (two daemons started back to back).
    """
    lo, hi = _ephemeral_range()
    candidates = [p for p in (*range(10000, lo), *range(hi + 1, 65536)) if p not in _handed_out]
    if not candidates:   # a kernel that calls every port ephemeral: nothing better than the kernel's pick
        candidates = [0]
    for port in random.sample(candidates, min(tries, len(candidates))):
        bound = _bind_test(host, port)
        if bound is not None:
            _handed_out.add(bound)
            return bound
    raise OSError(f"no free TCP port on {host} among {tries} tried")


def port_is_free(host: str, port: int) -> bool:
    """Can ``host:port`` be bound now? (``host`` as in an endpoint: ``[::1]`` for IPv6.)"""
    return _bind_test(host, port) is not None


def _bind_test(host: str, port: int) -> int | None:
    bare = host.strip("[]")
    family = socket.AF_INET6 if ":" in bare else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((bare, port))
        except OSError:
            return None
        return int(s.getsockname()[1])
