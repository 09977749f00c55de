"""Mutual TLS and access control for a deployment through a Zenoh router (``flexstate keys``).

A small private CA signs one certificate per role; the router requires a certificate from
that CA on every link (mutual TLS) and grants each role, by its certificate's common name,
only the key expressions it needs (default deny). Everything here is data in, data out:
the certificates come from ``cryptography``, the Zenoh configurations are plain dicts, and
``write_deployment`` is the only function that touches the disk.

How Zenoh 1.x applies the rules (zenoh's ``access_control`` interceptor, checked here with
real processes): the router checks every message on each link, *ingress* (what a node sends
to the router) and *egress* (what the router forwards to it), against the rules of the
subjects that link matches (``cert_common_names``: the CN of the certificate the peer
presented). A message reaches its destination only if the sender's ingress and the
receiver's egress both allow it. Declarations count too: a publisher learns that a
subscriber exists (``matching_status``) only if the subscriber's declaration may pass
egress to it, and a client may hold back its puts until it does.

Wildcards do not match ``@``-chunks in Zenoh key expressions, so the decision publisher's
``zenoh.ext`` machinery (cache queryable, heartbeats, liveliness token under
``<key>/@adv/...``) needs rules of its own.
"""

from __future__ import annotations

import base64
import datetime as dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flexstate.errors import ConfigError, FlexstateError

__all__ = ["ROLES", "CLIENT_ROLES", "TlsEndpoint", "parse_tls_endpoint", "common_name", "role_rights",
           "access_control", "router_config", "client_config", "KeyPair", "make_ca", "issue",
           "write_deployment", "renew_role", "CertExpiry", "certificates_of", "expiry_problems",
           "CertificateWatch"]

ROLES = ("router", "daemon", "camera", "controller", "viewer", "replay")
CLIENT_ROLES = ROLES[1:]
DEFAULT_DAYS = 365
# The CA outlives the roles' certificates by years: a role is renewed with `keys --renew`
# against the same CA, so no other config changes (they expired the same second before).
DEFAULT_CA_DAYS = 3650

# Per direction, what a node may send (ingress at the router) and receive (egress to it) for
# each kind of use of a key expression.
_USES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # use: (ingress messages, egress messages)
    "publish": (("put", "delete"), ("declare_subscriber",)),
    "subscribe": (("declare_subscriber",), ("put", "delete")),
    "get": (("query",), ("reply", "declare_queryable")),
    "answer": (("declare_queryable", "reply"), ("query",)),
    "token": (("liveliness_token",), ()),
    "watch": (("declare_liveliness_subscriber", "liveliness_query"), ("liveliness_token",)),
}


def _keys(prefix: str, *whats: str) -> list[str]:
    return [f"{prefix}/*/{w}" for w in whats]


def role_rights(prefix: str) -> dict[str, dict[str, list[str]]]:
    """Each client role's key expressions, by use (``publish``, ``subscribe``, ``get``,
    ``answer``, ``token``, ``watch``). ``<prefix>/*/decision/@adv/**`` is the zenoh.ext
    protocol of the decision publisher (history, miss recovery, publisher detection):
    the daemon answers and publishes there, readers only ask and listen."""
    adv = [f"{prefix}/*/decision/@adv/**"]
    alive = _keys(prefix, "alive")
    reader = {"subscribe": _keys(prefix, "belief", "decision", "preview") + adv,
              "get": _keys(prefix, "status", "belief", "decision") + adv,
              "watch": alive + adv}
    camera = {"publish": _keys(prefix, "frames", "episode"), "watch": alive}
    controller = {"publish": _keys(prefix, "episode", "outcome"),
                  # "get anything", plus the decisions as they come: a controller acts on an
                  # early decision the moment it is published.
                  "get": [f"{prefix}/**"] + adv,
                  "subscribe": _keys(prefix, "decision") + adv,
                  "watch": alive + adv}
    rights = {
        "daemon": {"subscribe": _keys(prefix, "frames", "episode", "outcome"),
                   "publish": _keys(prefix, "belief", "decision", "preview") + adv,
                   "answer": _keys(prefix, "status", "belief", "decision") + adv,
                   "token": alive + adv,
                   # At start it asks whether another daemon serves its camera already.
                   "watch": alive},
        "camera": camera,
        "controller": controller,
        # The live view's tally counts told outcomes and names sequences: it reads the
        # episode and outcome messages too (never publishes them).
        "viewer": {**reader, "subscribe": reader["subscribe"] + _keys(prefix, "episode", "outcome")},
        "replay": _union(camera, reader, controller),
    }
    return rights


def _union(*rights: dict[str, list[str]]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for r in rights:
        for use, keys in r.items():
            out.setdefault(use, [])
            out[use] += [k for k in keys if k not in out[use]]
    return out


def common_name(role: str) -> str:
    """The certificate common name of a role, the subject the router's rules name."""
    if role not in ROLES:
        raise ConfigError(f"role {role!r}: not one of {', '.join(ROLES)}")
    return f"flexstate-{role}"


def access_control(prefix: str) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per client role
    (by certificate common name), its rules allowing exactly ``role_rights``."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, uses in role_rights(prefix).items():
        ids = []
        for use, keys in uses.items():
            for flow, messages in zip(("ingress", "egress"), _USES[use], strict=True):
                if not messages:
                    continue
                rid = f"{role}-{use}-{flow}"
                rules.append({"id": rid, "permission": "allow", "flows": [flow],
                              "messages": list(messages), "key_exprs": list(keys)})
                ids.append(rid)
        subjects.append({"id": role, "cert_common_names": [common_name(role)]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True, kw_only=True)
class TlsEndpoint:
    host: str       # as written, IPv6 without brackets
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tls/{host}:{self.port}"

    @property
    def is_ip(self) -> bool:
        return _ip(self.host) is not None


_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9-]+)/(?:\[(?P<ip6>[^\]]+)\]|(?P<host>[^:/\[\]#?]+)):(?P<port>\d+)$")


def parse_tls_endpoint(endpoint: str) -> TlsEndpoint:
    """``tls/HOST:PORT`` where clients reach the router; ConfigError saying what to write."""
    m = _ENDPOINT.match(endpoint.strip())
    example = "e.g. tls/router.lab:7447 or tls/10.0.0.2:7447"
    if not m:
        raise ConfigError(f"--router {endpoint!r}: expected tls/HOST:PORT, {example}")
    if m["proto"] != "tls":
        raise ConfigError(f"--router {endpoint!r}: the router's endpoint must be a tls/ one "
                          f"(mutual TLS), {example}")
    host = m["ip6"] or m["host"]
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ConfigError(f"--router {endpoint!r}: port {port} is not in 1-65535")
    ip = _ip(host)
    if ip is not None and ip.is_unspecified:
        raise ConfigError(f"--router {endpoint!r}: clients connect to this address, and {host} is "
                          f"nobody's; give the router's name or address ({example}); to listen on "
                          f"every interface run `flexstate router -c router.json5 -l tls/0.0.0.0:{port}`")
    return TlsEndpoint(host=host, port=port)


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


# Zenoh's shared memory off in every role: on one host it hands payloads of 3 KiB and more
# over in a 16 MiB pool per sending session, and the receiver keeps a dead sender's pool
# mapped (the daemon's resident set grew at every restart of the camera sender:
# docs/performance.md, *Soak with faults through the secured router*). Across hosts it is
# never used, so off costs nothing there; on one host, a copy of each frame.
_NO_SHM = {"enabled": False}


def router_config(endpoint: TlsEndpoint, ca_pem: bytes, cert_pem: bytes, key_pem: bytes,
                  prefix: str) -> dict[str, Any]:
    """The router's Zenoh configuration: listens on ``endpoint`` only, TLS only, a client
    certificate from the CA required, access control on. Certificates inline (base64 of the
    PEM), so the file alone is the router's whole identity and can be mounted anywhere."""
    return {
        "mode": "router",
        "listen": {"endpoints": [str(endpoint)]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": dict(_NO_SHM), "link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate_base64": _b64(ca_pem),
            "listen_certificate_base64": _b64(cert_pem),
            "listen_private_key_base64": _b64(key_pem),
            "enable_mtls": True,
            "close_link_on_expiration": True,
        }}},
        "access_control": access_control(prefix),
    }


def client_config(endpoint: TlsEndpoint, ca_pem: bytes, cert_pem: bytes, key_pem: bytes) -> dict[str, Any]:
    """A role's Zenoh configuration: client mode, connecting to the router over TLS with the
    role's certificate, checking that the router's certificate names ``endpoint``'s host."""
    return {
        "mode": "client",
        "connect": {"endpoints": [str(endpoint)]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": dict(_NO_SHM), "link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate_base64": _b64(ca_pem),
            "connect_certificate_base64": _b64(cert_pem),
            "connect_private_key_base64": _b64(key_pem),
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "close_link_on_expiration": True,
        }}},
    }


@dataclass(frozen=True)
class KeyPair:
    key_pem: bytes    # PKCS#8, unencrypted (the file is 0600)
    cert_pem: bytes


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _validity(days: int) -> tuple[dt.datetime, dt.datetime]:
    if days < 1:
        raise ConfigError(f"--days {days}: a certificate must be valid for at least 1 day")
    now = dt.datetime.now(dt.UTC)
    return now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)   # a little clock skew


def make_ca(days: int = DEFAULT_DAYS, name: str = "flexstate private CA") -> KeyPair:
    """A self-signed CA certificate (path length 0: it signs end-entity certificates only)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import NameOID

    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    not_before, not_after = _validity(days)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    return KeyPair(_pem_key(key), cert.public_bytes(serialization.Encoding.PEM))


def issue(ca: KeyPair, role: str, days: int = DEFAULT_DAYS, hosts: Sequence[str] = ()) -> KeyPair:
    """A certificate for ``role`` signed by ``ca``: CN = ``common_name(role)``; the router's
    is a server certificate for ``hosts`` (DNS names or IP addresses), the others client
    certificates."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_key = serialization.load_pem_private_key(ca.key_pem, password=None)
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    key = _new_key()
    not_before, not_after = _validity(days)
    server = role == "router"
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name(role))]))
         .issuer_name(ca_cert.subject).public_key(key.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(not_before).not_valid_after(min(not_after, ca_cert.not_valid_after_utc))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                      content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=False,
                                      encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                               else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                        critical=False))
    if server:
        if not hosts:
            raise ConfigError("the router's certificate needs at least one host name or address")
        names: list[x509.GeneralName] = []
        for h in dict.fromkeys(hosts):
            ip = _ip(h)
            names.append(x509.IPAddress(ip) if ip is not None else x509.DNSName(h))
        b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    return KeyPair(_pem_key(key), cert.public_bytes(serialization.Encoding.PEM))


_HOST = re.compile(r"^(?=.{1,253}$)(\*\.)?[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                   r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def _check_host(h: str) -> str:
    if _ip(h) is None and not _HOST.match(h):
        raise ConfigError(f"--host {h!r}: not a DNS name or an IP address (e.g. router.lab, 10.0.0.2)")
    return h


def _write(path: Path, data: bytes, secret: bool) -> None:
    mode = 0o600 if secret else 0o644
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)       # O_CREAT's mode is masked by the umask; this is not
        os.write(fd, data)
    finally:
        os.close(fd)


def _json5(doc: dict[str, Any], header: str) -> bytes:
    return (f"// {header}\n" + json.dumps(doc, indent=2) + "\n").encode()


def write_deployment(out: Path, router: str, *, hosts: Iterable[str] = (), days: int = DEFAULT_DAYS,
                     prefix: str = "flexstate", force: bool = False, ca_days: int | None = None) -> list[Path]:
    """Write the CA, a certificate and key per role and one Zenoh configuration per role
    into ``out``; returns the files written. Keys and configurations (they hold the keys)
    are 0600."""
    from flexstate_clients import wire

    try:
        wire.Keys(prefix, wire.DEFAULT_CAM)
    except wire.WireError as exc:
        raise ConfigError(f"--prefix: {exc}") from None
    endpoint = parse_tls_endpoint(router)
    names = [endpoint.host, *(_check_host(h) for h in hosts)]
    if out.exists() and not out.is_dir():
        raise FlexstateError(f"{out}: exists and is not a directory; give a directory for the keys")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise FlexstateError(f"{out}: not empty (keys already there?); give an empty or new "
                             f"directory, or --force to replace the files flexstate keys writes "
                             f"(every certificate then changes: copy the new configs everywhere)")
    ca_days = max(DEFAULT_CA_DAYS, 2 * days) if ca_days is None else ca_days
    if ca_days <= days:
        raise ConfigError(f"--ca-days {ca_days}: the CA must outlive the roles' certificates (--days {days})")
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    ca = make_ca(ca_days)
    written: list[Path] = []

    def put(name: str, data: bytes, secret: bool) -> None:
        _write(out / name, data, secret)
        written.append(out / name)

    put("ca.pem", ca.cert_pem, secret=False)
    put("ca.key", ca.key_pem, secret=True)
    for role in ROLES:
        pair = issue(ca, role, days, names if role == "router" else ())
        put(f"{role}.pem", pair.cert_pem, secret=False)
        put(f"{role}.key", pair.key_pem, secret=True)
        if role == "router":
            doc = router_config(endpoint, ca.cert_pem, pair.cert_pem, pair.key_pem, prefix)
            header = (f"flexstate keys: the router, listening on {endpoint}, mutual TLS, access "
                      f"control on {prefix}/** (default deny). Holds its private key: keep it 0600.")
        else:
            doc = client_config(endpoint, ca.cert_pem, pair.cert_pem, pair.key_pem)
            header = (f"flexstate keys: role {role} (certificate CN {common_name(role)}), client "
                      f"of the router at {endpoint}. Holds its private key: keep it 0600.")
        put(f"{role}.json5", _json5(doc, header), secret=True)
    return written


def _read_json5(path: Path) -> tuple[str, dict[str, Any]]:
    """A config ``write_deployment`` wrote: its ``//`` header line and the JSON after it."""
    lines = path.read_text().splitlines()
    header = "\n".join(ln for ln in lines if ln.lstrip().startswith("//"))
    try:
        return header, json.loads("\n".join(ln for ln in lines if not ln.lstrip().startswith("//")))
    except ValueError as exc:
        raise FlexstateError(f"{path}: not a config `flexstate keys` wrote ({exc}); make a new "
                             "deployment with `flexstate keys DIR --force`") from None


def renew_role(out: Path, role: str, days: int = DEFAULT_DAYS) -> tuple[list[Path], KeyPair]:
    """A new certificate and key for ``role`` from the CA in ``out`` (``ca.pem``, ``ca.key``),
    written over ``role.pem``, ``role.key`` and into ``role.json5`` (the rest of that config,
    and every other role's, unchanged). Returns the files written and the new pair."""
    from cryptography import x509

    common_name(role)   # a known role
    ca_files = [out / "ca.pem", out / "ca.key"]
    missing = [p.name for p in ca_files if not p.is_file()]
    if missing:
        raise FlexstateError(f"{out}: no {' or '.join(missing)}; renewing needs the CA that signed the "
                             "deployment (ca.key kept offline: bring it back for the renewal)")
    cfg_path = out / f"{role}.json5"
    if not cfg_path.is_file():
        raise FlexstateError(f"{cfg_path}: no such file; `flexstate keys DIR --router ...` writes one per role")
    ca = KeyPair(ca_files[1].read_bytes(), ca_files[0].read_bytes())
    ca_cert = x509.load_pem_x509_certificate(ca.cert_pem)
    if ca_cert.not_valid_after_utc <= dt.datetime.now(dt.UTC) + dt.timedelta(days=1):
        raise FlexstateError(f"{out}/ca.pem: the CA itself expires on {ca_cert.not_valid_after_utc:%Y-%m-%d}; "
                             "make a new deployment with `flexstate keys DIR --force`")
    header, doc = _read_json5(cfg_path)
    hosts: list[str] = []
    if role == "router":
        try:
            old = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
            san = old.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            hosts = [*san.get_values_for_type(x509.DNSName), *map(str, san.get_values_for_type(x509.IPAddress))]
        except (OSError, ValueError, x509.ExtensionNotFound):
            hosts = [parse_tls_endpoint(doc["listen"]["endpoints"][0]).host]
    pair = issue(ca, role, days, hosts)
    tls = doc.get("transport", {}).get("link", {}).get("tls", {})
    side = "listen" if role == "router" else "connect"
    if f"{side}_certificate_base64" not in tls:
        raise FlexstateError(f"{cfg_path}: has no inline {side} certificate; not a config `flexstate keys` wrote")
    tls[f"{side}_certificate_base64"] = _b64(pair.cert_pem)
    tls[f"{side}_private_key_base64"] = _b64(pair.key_pem)
    tls["root_ca_certificate_base64"] = _b64(ca.cert_pem)
    written = []
    for name, data, secret in ((f"{role}.pem", pair.cert_pem, False), (f"{role}.key", pair.key_pem, True),
                               (f"{role}.json5", (header + "\n" + json.dumps(doc, indent=2) + "\n").encode(), True)):
        _write(out / name, data, secret)
        written.append(out / name)
    return written, pair


# -- certificate expiry: said before it bites -----------------------------------------------
EXPIRY_WARN_DAYS = 30
CHECK_EVERY_S = 24 * 3600.0
_TLS_CERTS = (("connect_certificate", "this role's certificate"), ("listen_certificate", "this role's certificate"),
              ("root_ca_certificate", "the CA certificate"))


@dataclass(frozen=True)
class CertExpiry:
    what: str                # "this role's certificate" or "the CA certificate"
    subject: str             # its common name
    not_after: dt.datetime

    def days_left(self, now: dt.datetime) -> float:
        return (self.not_after - now).total_seconds() / 86400.0


def certificates_of(conf: Any) -> list[CertExpiry]:
    """The certificates a ``zenoh.Config`` presents or trusts (inline base64 or file paths
    under ``transport/link/tls``), with their expiry; none when it has no TLS."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    out: list[CertExpiry] = []
    for key, what in _TLS_CERTS:
        pems: list[bytes] = []
        for suffix, read in (("_base64", lambda v: base64.b64decode(v)), ("", lambda v: Path(v).read_bytes())):
            try:
                value = json.loads(conf.get_json(f"transport/link/tls/{key}{suffix}") or "null")
                if value:
                    pems.append(read(value))
            except Exception:  # noqa: BLE001 - absent or unreadable: Zenoh says so itself
                continue
        for pem in pems:
            try:
                cert = x509.load_pem_x509_certificate(pem)
            except ValueError:
                continue
            cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            out.append(CertExpiry(what, cn[0].value if cn else "?", cert.not_valid_after_utc))
    return out


def expiry_problems(certs: Sequence[CertExpiry], now: dt.datetime | None = None,
                    warn_days: float = EXPIRY_WARN_DAYS) -> list[tuple[str, str]]:
    """(``"error"`` or ``"warning"``, text) for each certificate expired or expiring within
    ``warn_days``; the text says how to renew."""
    now = now or dt.datetime.now(dt.UTC)
    out = []
    for c in certs:
        left = c.days_left(now)
        how = ("make a new deployment with `flexstate keys DIR --force` (every config changes)"
               if c.what == "the CA certificate" else
               f"renew it with `flexstate keys DIR --renew {c.subject.removeprefix('flexstate-')}`")
        when = c.not_after.strftime("%Y-%m-%d %H:%M UTC")
        if left <= 0:
            out.append(("error", f"{c.what} ({c.subject}) expired on {when}: the router refuses this link; {how}"))
        elif left <= warn_days:
            out.append(("warning", f"{c.what} ({c.subject}) expires on {when}, in {left:.0f} days; {how}"))
    return out


class CertificateWatch:
    """The expiry of a process's certificates: ``check()`` at start (raises FlexstateError when
    one has expired, logs a warning within ``warn_days``), then ``start(stop)`` checks again
    every day and at the moment one expires (an expired link is closed by Zenoh, and the
    process would otherwise go quiet without a word). ``summary()`` for status."""

    def __init__(self, certs: Sequence[CertExpiry], clock: Any = None, warn_days: float = EXPIRY_WARN_DAYS) -> None:
        self.certs = list(certs)
        self.clock = clock or (lambda: dt.datetime.now(dt.UTC))
        self.warn_days = warn_days
        self.thread: Any = None

    @classmethod
    def of(cls, conf: Any) -> CertificateWatch:
        try:
            return cls(certificates_of(conf))
        except ImportError:      # no `cryptography`: nothing to read the certificates with
            return cls([])

    def problems(self) -> list[tuple[str, str]]:
        return expiry_problems(self.certs, self.clock(), self.warn_days)

    def log(self, found: list[tuple[str, str]] | None = None) -> list[tuple[str, str]]:
        import logging

        from flexstate_service.logs import event

        found = self.problems() if found is None else found
        for level, text in found:
            event(logging.ERROR if level == "error" else logging.WARNING,
                  "certificate_expired" if level == "error" else "certificate_expiring", detail=text)
        return found

    def check(self) -> None:
        """At start: a FlexstateError naming the expired certificate (Zenoh would say only
        "Unable to connect"; the command prints it as its one line), a warning line for one
        that expires soon."""
        found = self.problems()
        errors = [text for level, text in found if level == "error"]
        if errors:
            raise FlexstateError(errors[0])
        self.log(found)

    def summary(self) -> list[dict[str, Any]]:
        now = self.clock()
        return [{"what": c.what, "subject": c.subject, "not_after": c.not_after.isoformat(),
                 "days_left": round(c.days_left(now), 1), "expired": c.days_left(now) <= 0} for c in self.certs]

    def _next_wait(self) -> float:
        now = self.clock()
        waits = [CHECK_EVERY_S]
        for c in self.certs:
            for mark in (c.not_after - dt.timedelta(days=self.warn_days), c.not_after):
                s = (mark - now).total_seconds()
                if s > 0:
                    waits.append(s + 1.0)
        return min(waits)

    def start(self, stop: Any) -> None:
        """Check daily and at each expiry until ``stop`` (a threading.Event) is set."""
        import threading

        if not self.certs:
            return

        def loop() -> None:
            while not stop.wait(self._next_wait()):
                self.log()

        self.thread = threading.Thread(target=loop, name="certificate-watch", daemon=True)
        self.thread.start()


def config_role(conf: Any) -> str | None:
    """The role whose certificate a ``zenoh.Config`` presents (``flexstate-<role>``), if any."""
    try:
        certs = certificates_of(conf)
    except ImportError:
        return None
    for c in certs:
        if c.what == "this role's certificate" and c.subject.startswith("flexstate-"):
            role = c.subject.removeprefix("flexstate-")
            return role if role in ROLES else None
    return None


def check_role_config(conf: Any, path: str | None, command: str, role: str) -> None:
    """ConfigError when the ``--zenoh-config`` file is another role's (``serve`` with the
    router's config was taken, then did what a router does; a viewer's is refused by the
    router's rules, silently): say whose it is and which file to use."""
    if not path:
        return
    mode = json.loads(conf.get_json("mode") or "null")
    found = config_role(conf)
    # A router's own configuration (its certificate, or access rules to enforce); a daemon in
    # router mode of the user's own making is not refused.
    guards = json.loads(conf.get_json("access_control/enabled") or "false")
    if role != "router" and mode == "router" and (found == "router" or guards):
        raise ConfigError(f"--zenoh-config {path}: a router-mode configuration, not a {role}'s (for a "
                          f"deployment made by `flexstate keys`, use its {role}.json5; the router runs "
                          "with `flexstate router --zenoh-config router.json5`)")
    if found is not None and found != role:
        raise ConfigError(f"--zenoh-config {path}: the {found}'s configuration (certificate CN "
                          f"{common_name(found)}); the router's rules let only the {role} do what "
                          f"`flexstate {command}` does: use the deployment's {role}.json5")


_VERBS = {"publish": "publish", "subscribe": "receive", "get": "ask for", "answer": "answer for",
          "token": "declare", "watch": "watch"}


def role_lacks(conf: Any, prefix: str, use: str, what: str) -> str | None:
    """What a client command can say before it runs into the router's rules in silence (a
    ``record`` that records nothing, a ``replay`` that finds "no daemon"): None when the
    config's role may ``use`` (``publish``, ``subscribe``, ...) ``<prefix>/*/<what>``, or has
    no flexstate certificate; else one sentence naming the role and the roles that may."""
    role = config_role(conf)
    if role is None or role == "router":
        return None
    rights = role_rights(prefix)
    key = f"{prefix}/*/{what}"
    if key in rights.get(role, {}).get(use, []):
        return None
    able = [r for r, uses in rights.items() if key in uses.get(use, [])]
    who = f"only the {' and '.join(able)} may" if able else "no role may"
    return (f"this is the {role}'s configuration (certificate CN {common_name(role)}): the router's rules "
            f"do not let it {_VERBS.get(use, use)} {what} ({who})")
