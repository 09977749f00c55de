"""``flexstate keys``: a private CA, a certificate per role and one Zenoh config per role."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["HELP", "add_arguments", "run"]

HELP = "write a private CA, certificates and Zenoh configs for a secured deployment (mutual TLS, access control)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from flexstate_service.security import DEFAULT_DAYS

    parser.add_argument("dir", type=Path, metavar="DIR", help="directory to write into (new or empty)")
    parser.add_argument("--router", required=True, metavar="ENDPOINT",
                        help="where the clients reach the router, tls/HOST:PORT (e.g. tls/router.lab:7447); "
                             "the router listens there")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="another name or address of the router in its certificate (repeatable)")
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS,
                        help=f"validity of the certificates in days (default {DEFAULT_DAYS})")
    parser.add_argument("--prefix", default="flexstate",
                        help="the key prefix the access rules cover (default flexstate)")
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty DIR, replacing the files of an earlier run")


def run(args: argparse.Namespace) -> int:
    from flexstate.errors import FlexstateError

    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise FlexstateError("the `cryptography` package is needed to make certificates: "
                             "pip install 'flexstate[tls]'") from None
    from flexstate_service.security import ROLES, common_name, write_deployment

    written = write_deployment(args.dir, args.router, hosts=args.host, days=args.days,
                               prefix=args.prefix, force=args.force)
    print(f"wrote {len(written)} files into {args.dir}/ (keys and configs 0600):")
    print("  ca.pem, ca.key        the private CA (nothing runs with ca.key: keep it offline)")
    for role in ROLES:
        use = ("the router's --zenoh-config" if role == "router"
               else f"--zenoh-config of the {role} (certificate CN {common_name(role)})")
        print(f"  {role + '.json5':<20}  {use}")
    print(f"start the router with: flexstate router --zenoh-config {args.dir / 'router.json5'}")
    return 0
