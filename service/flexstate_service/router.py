"""``flexstate router``: a Zenoh router from the Python package, until SIGINT or SIGTERM.

The standalone router (``zenohd``) is not installable from the package registries; a
router-mode session of the eclipse-zenoh package routes the same way (it is the same Rust
runtime, without the plugins). ``docker/compose.yaml`` runs the upstream router image with
the same configuration file.

Also runnable as ``python -m flexstate_service.router [flags]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from flexstate_clients.zenoh_args import DEFAULT_ENDPOINT, add_zenoh_arguments, zenoh_reason

__all__ = ["HELP", "add_arguments", "run", "main"]

HELP = "run a Zenoh router (the processes of a deployment meet through it)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    parser.add_argument("--log-format", default="kv", choices=["kv", "json"],
                        help="log lines on stderr (default kv)")
    add_zenoh_arguments(parser)
    parser.epilog = (f"Without --zenoh-config or --listen it listens on {DEFAULT_ENDPOINT} (this host "
                     "only). For a secured deployment: `flexstate keys DIR --router tls/HOST:PORT`, "
                     "then `flexstate router --zenoh-config DIR/router.json5`.")


def router_conf(args: argparse.Namespace):
    """The router's ``zenoh.Config``; FlexstateError for a file or flags that are no router's."""
    import zenoh

    from flexstate.errors import ConfigError
    from flexstate_clients.zenoh_args import zenoh_config

    if getattr(args, "mode", None) not in (None, "router"):
        raise ConfigError(f"--mode {args.mode}: `flexstate router` runs in router mode only")
    if args.zenoh_config:
        try:
            conf = zenoh.Config.from_file(args.zenoh_config)
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ConfigError(f"--zenoh-config {args.zenoh_config}: {zenoh_reason(exc)}") from None
        mode = json.loads(conf.get_json("mode") or "null")
        if mode not in (None, "router"):
            raise ConfigError(f"--zenoh-config {args.zenoh_config}: a {mode}-mode configuration, not a "
                              "router's (for a deployment made by `flexstate keys`, use its router.json5)")
    listen = args.listen
    if not args.zenoh_config and not listen:
        listen = [DEFAULT_ENDPOINT]
    try:
        return zenoh_config(args, role="server", mode="router", listen=listen, connect=args.connect)
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError(zenoh_reason(exc)) from None


def _why_not(conf) -> str:
    """The likely cause of a router that does not start: a listen host that does not resolve
    here (a name for the clients, e.g. router.lab, may not be this host's), else a port taken
    or a certificate unreadable."""
    import re
    import socket

    for ep in json.loads(conf.get_json("listen/endpoints") or "[]"):
        m = re.match(r"^[a-z0-9-]+/(?:\[(?P<ip6>[^\]]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>\d+)", str(ep))
        host = m and (m["ip6"] or m["host"])
        if not host:
            continue
        try:
            socket.getaddrinfo(host, int(m["port"]))
        except (OSError, UnicodeError):
            return (f"the name {host} of the listen endpoint {ep} does not resolve on this host: listen on "
                    f"an address of it, e.g. -l {str(ep).split('/')[0]}/0.0.0.0:{m['port']}, or add {host} "
                    "to /etc/hosts; the clients keep the name")
    return "is the port taken, or a certificate file unreadable?"


def run(args: argparse.Namespace) -> int:
    import zenoh

    from flexstate.errors import FlexstateError
    from flexstate_service.logs import event, setup_logging

    setup_logging(args.log_level, args.log_format)
    # Zenoh's own log (RUST_LOG, e.g. zenoh::net::routing::interceptor=trace shows every
    # message the access rules allow or deny); errors only by default.
    zenoh.init_log_from_env_or("error")
    conf = router_conf(args)
    stop = threading.Event()
    from flexstate_service.security import CertificateWatch, check_role_config

    check_role_config(conf, args.zenoh_config, "router", "router")
    certs = CertificateWatch.of(conf)
    certs.check()          # expired: one line saying which and how to renew
    certs.start(stop)      # daily, and at each expiry: a warning or an error line

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise FlexstateError(f"cannot start the router: {zenoh_reason(exc)} ({_why_not(conf)})") from None
    with session:
        listen = json.loads(conf.get_json("listen/endpoints") or "[]")
        acl = json.loads(conf.get_json("access_control/enabled") or "false")
        event(logging.INFO, "router_started", zid=str(session.info.zid()), listen=listen,
              access_control=acl)
        while not stop.wait(0.5):
            pass
        event(logging.INFO, "router_stopped")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from flexstate_service.cli import main as cli_main

    return cli_main(["router", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
