"""``flexstate keys``: a private CA, a certificate per role and one Zenoh config per role;
``--renew ROLE`` gives one role a new certificate from the same CA."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["HELP", "add_arguments", "run"]

HELP = "write a private CA, certificates and Zenoh configs for a secured deployment (mutual TLS, access control)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from flexstate_service.security import DEFAULT_CA_DAYS, DEFAULT_DAYS, ROLES

    parser.add_argument("dir", type=Path, metavar="DIR", help="directory to write into (new or empty)")
    parser.add_argument("--router", default=None, metavar="ENDPOINT",
                        help="where the clients reach the router, tls/HOST:PORT (e.g. tls/router.lab:7447); "
                             "the router listens there (needed unless --renew)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="another name or address of the router in its certificate (repeatable)")
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS,
                        help=f"validity of the roles' certificates in days (default {DEFAULT_DAYS})")
    parser.add_argument("--ca-days", type=int, default=None,
                        help=f"validity of the CA in days, longer than --days (default {DEFAULT_CA_DAYS}, "
                             "or twice --days if more): roles are renewed against it")
    parser.add_argument("--prefix", default="flexstate",
                        help="the key prefix the access rules cover (default flexstate)")
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty DIR, replacing the files of an earlier run")
    parser.add_argument("--renew", action="append", default=None, choices=ROLES, metavar="ROLE",
                        help=f"a new certificate for ROLE ({', '.join(ROLES)}; repeatable) from the CA in DIR "
                             "(ca.pem and ca.key), valid --days: rewrites ROLE.pem, ROLE.key and ROLE.json5, "
                             "nothing else; copy the new ROLE.json5 where that role runs")


def run(args: argparse.Namespace) -> int:
    from flexstate.errors import ConfigError, FlexstateError

    try:
        import cryptography  # noqa: F401
    except ImportError:
        raise FlexstateError("the `cryptography` package is needed to make certificates: "
                             "pip install 'flexstate[tls]'") from None
    from flexstate_service.security import ROLES, common_name, renew_role, write_deployment

    if args.renew:
        if args.router or args.host or args.force or args.ca_days is not None:
            raise ConfigError("--renew takes DIR and --days only (the endpoint, hosts and CA stay as they are)")
        if args.days < 1:
            raise ConfigError(f"--days {args.days}: a certificate must be valid for at least 1 day")
        for role in dict.fromkeys(args.renew):
            written, pair = renew_role(args.dir, role, args.days)
            from cryptography import x509

            until = x509.load_pem_x509_certificate(pair.cert_pem).not_valid_after_utc
            print(f"renewed {role} (CN {common_name(role)}), valid until {until:%Y-%m-%d}: "
                  f"{', '.join(p.name for p in written)}; copy {args.dir / (role + '.json5')} where it runs "
                  "and restart it")
        return 0
    if not args.router:
        raise ConfigError("--router ENDPOINT is needed (where the clients reach the router, e.g. "
                          "tls/router.lab:7447), unless you --renew a role")
    written = write_deployment(args.dir, args.router, hosts=args.host, days=args.days,
                               prefix=args.prefix, force=args.force, ca_days=args.ca_days)
    print(f"wrote {len(written)} files into {args.dir}/ (keys and configs 0600):")
    print("  ca.pem, ca.key        the private CA (nothing runs with ca.key: keep it offline)")
    for role in ROLES:
        use = ("the router's --zenoh-config" if role == "router"
               else f"--zenoh-config of the {role} (certificate CN {common_name(role)})")
        print(f"  {role + '.json5':<20}  {use}")
    print(f"start the router with: flexstate router --zenoh-config {args.dir / 'router.json5'}")
    return 0
