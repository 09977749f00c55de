"""`flexstate keys` and the access rules it writes (real certificates from `cryptography`, the
configs parsed by Zenoh itself); the rules at work: tests/integration/test_secure_router.py."""

from __future__ import annotations

import base64
import datetime as dt
import json
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from flexstate.errors import ConfigError, FlexstateError
from flexstate_service.cli import main
from flexstate_service.security import (
    CLIENT_ROLES,
    ROLES,
    access_control,
    common_name,
    parse_tls_endpoint,
    role_rights,
)


def _keys(tmp_path: Path, *args: str) -> int:
    return main(["keys", str(tmp_path), *args])


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _json5(path: Path) -> dict:
    return json.loads("\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//")))


def test_writes_a_ca_a_certificate_and_a_config_per_role(tmp_path: Path) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/router.lab:7447", "--host", "10.0.0.2", "--host", "localhost",
                 "--days", "30") == 0
    ca = _cert(out / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in ROLES:
        cert = _cert(out / f"{role}.pem")
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == common_name(role)
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).days
        assert 29 <= days <= 30
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH if role == "router" else ExtendedKeyUsageOID.CLIENT_AUTH]
        # Every config is one Zenoh reads.
        zenoh.Config.from_file(str(out / f"{role}.json5"))
    san = _cert(out / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["router.lab", "localhost"]
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.2"]


def test_keys_and_configs_are_0600_certificates_readable(tmp_path: Path) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447") == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for path in out.iterdir():
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o644 if path.suffix == ".pem" else 0o600), path.name


def test_configs_router_listens_clients_connect_all_over_mutual_tls(tmp_path: Path) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/[::1]:7447", "--prefix", "lab1") == 0
    router = _json5(out / "router.json5")
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tls/[::1]:7447"]
    tls = router["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and router["transport"]["link"]["protocols"] == ["tls"]
    assert router["transport"]["shared_memory"] == {"enabled": False}   # see security._NO_SHM
    assert router["access_control"]["enabled"] is True
    assert router["access_control"]["default_permission"] == "deny"
    assert all(k.startswith("lab1/") for r in router["access_control"]["rules"] for k in r["key_exprs"])
    for role in CLIENT_ROLES:
        doc = _json5(out / f"{role}.json5")
        assert doc["mode"] == "client" and doc["connect"]["endpoints"] == ["tls/[::1]:7447"]
        ctls = doc["transport"]["link"]["tls"]
        assert ctls["verify_name_on_connect"] is True and ctls["enable_mtls"] is True
        assert doc["transport"]["shared_memory"] == {"enabled": False}
        assert {"connect_certificate_base64", "connect_private_key_base64",
                "root_ca_certificate_base64"} <= set(ctls)


def test_a_non_empty_directory_needs_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447") == 0
    first = (out / "ca.pem").read_bytes()
    capsys.readouterr()
    assert _keys(out, "--router", "tls/127.0.0.1:7447") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flexstate keys: error:") and "--force" in err and len(err.splitlines()) == 1
    assert (out / "ca.pem").read_bytes() == first
    assert _keys(out, "--router", "tls/127.0.0.1:7447", "--force") == 0
    assert (out / "ca.pem").read_bytes() != first


@pytest.mark.parametrize("endpoint, says", [
    ("tcp/127.0.0.1:7447", "must be a tls/ one"),
    ("tls/127.0.0.1", "expected tls/HOST:PORT"),
    ("127.0.0.1:7447", "expected tls/HOST:PORT"),
    ("tls/127.0.0.1:70000", "not in 1-65535"),
    ("tls/0.0.0.0:7447", "flexstate router -c router.json5 -l tls/0.0.0.0:7447"),
    ("tls/[::]:7447", "nobody's"),
])
def test_a_bad_router_endpoint_says_what_to_write(endpoint: str, says: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert _keys(tmp_path / "k", "--router", endpoint) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "k").exists()


@pytest.mark.parametrize("args, says", [
    (["--host", "bad host!"], "--host 'bad host!'"),
    (["--days", "0"], "--days 0"),
    (["--prefix", "a/*"], "--prefix"),
])
def test_other_bad_flags_say_which(args: list[str], says: str, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert _keys(tmp_path / "k", "--router", "tls/127.0.0.1:7447", *args) == 2
    assert says in capsys.readouterr().err


def test_parse_tls_endpoint() -> None:
    assert str(parse_tls_endpoint("tls/router.lab:7447")) == "tls/router.lab:7447"
    assert parse_tls_endpoint("tls/[fe80::1]:1").host == "fe80::1"
    with pytest.raises(ConfigError):
        parse_tls_endpoint("tls/a:b:7447")


def _allowed(acl: dict, role: str, flow: str, message: str) -> list[str]:
    policy = next(p for p in acl["policies"] if p["subjects"] == [role])
    rules = [r for r in acl["rules"] if r["id"] in policy["rules"]]
    return sorted({k for r in rules if flow in r["flows"] and message in r["messages"] for k in r["key_exprs"]})


def test_the_access_rules_give_each_role_what_the_issue_says() -> None:
    acl = access_control("p")
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {r: [common_name(r)] for r in CLIENT_ROLES}   # no rule names the router
    put = {r: _allowed(acl, r, "ingress", "put") for r in CLIENT_ROLES}
    assert put["camera"] == ["p/*/episode", "p/*/frames"]
    assert put["controller"] == ["p/*/episode", "p/*/outcome"]
    assert put["viewer"] == []
    assert put["replay"] == ["p/*/episode", "p/*/frames", "p/*/outcome"]
    assert put["daemon"] == ["p/*/belief", "p/*/decision", "p/*/decision/@adv/**", "p/*/preview"]
    # Only the daemon answers queries and declares tokens: nobody else can pose as it.
    for role in ("camera", "controller", "viewer", "replay"):
        assert _allowed(acl, role, "ingress", "declare_queryable") == []
        assert _allowed(acl, role, "ingress", "reply") == []
        assert _allowed(acl, role, "ingress", "liveliness_token") == []
    assert _allowed(acl, "daemon", "ingress", "liveliness_token") == ["p/*/alive", "p/*/decision/@adv/**"]
    # Every role sees the daemon's liveliness token.
    for role in ("camera", "controller", "viewer", "replay"):
        assert "p/*/alive" in _allowed(acl, role, "egress", "liveliness_token")
        assert "p/*/alive" in _allowed(acl, role, "ingress", "declare_liveliness_subscriber")
    assert _allowed(acl, "viewer", "ingress", "query") == ["p/*/belief", "p/*/decision",
                                                           "p/*/decision/@adv/**", "p/*/status"]
    assert "p/**" in _allowed(acl, "controller", "ingress", "query")
    assert _allowed(acl, "camera", "ingress", "query") == []
    assert set(role_rights("p")) == set(CLIENT_ROLES)


# -- expiry and renewal -------------------------------------------------------------------
def _reissue(out: Path, role: str, not_before: dt.datetime, not_after: dt.datetime) -> None:
    """Put a certificate for ``role`` with the given validity into its config (the CA's key
    signs it), as a deployment looks when that day comes."""
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    ca_key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    ca = _cert(out / "ca.pem")
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name(role))]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after).sign(ca_key, hashes.SHA256()))
    pem = cert.public_bytes(serialization.Encoding.PEM)
    doc = _json5(out / f"{role}.json5")
    side = "listen" if role == "router" else "connect"
    doc["transport"]["link"]["tls"][f"{side}_certificate_base64"] = base64.b64encode(pem).decode()
    (out / f"{role}.json5").write_text(json.dumps(doc))


def test_the_ca_outlives_the_roles_certificates(tmp_path: Path) -> None:
    # They expired the same second: renewing a role meant a new CA and every config anew.
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447", "--days", "30") == 0
    ca = _cert(out / "ca.pem")
    assert (ca.not_valid_after_utc - ca.not_valid_before_utc).days >= 3649
    assert all((_cert(out / f"{r}.pem").not_valid_after_utc - ca.not_valid_before_utc).days <= 31 for r in ROLES)
    assert _keys(tmp_path / "k2", "--router", "tls/127.0.0.1:7447", "--days", "30", "--ca-days", "20") == 2


def test_renew_gives_one_role_a_new_certificate_from_the_same_ca(tmp_path: Path, capsys) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/router.lab:7447", "--host", "10.0.0.2", "--days", "2") == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert _keys(out, "--renew", "daemon", "--renew", "router", "--days", "400") == 0
    said = capsys.readouterr().out
    assert "renewed daemon (CN flexstate-daemon), valid until" in said and "renewed router" in said
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    changed = sorted(n for n in after if after[n] != before[n])
    assert changed == sorted(f"{r}.{x}" for r in ("daemon", "router") for x in ("pem", "key", "json5"))
    ca = _cert(out / "ca.pem")
    for role in ("daemon", "router"):
        cert = _cert(out / f"{role}.pem")
        cert.verify_directly_issued_by(ca)
        assert (cert.not_valid_after_utc - cert.not_valid_before_utc).days >= 399
        conf = zenoh.Config.from_file(str(out / f"{role}.json5"))        # Zenoh reads it
        side = "listen" if role == "router" else "connect"
        inline = json.loads(conf.get_json(f"transport/link/tls/{side}_certificate_base64"))
        assert base64.b64decode(inline) == (out / f"{role}.pem").read_bytes()
    san = _cert(out / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["router.lab"]
    assert _json5(out / "daemon.json5")["connect"] == _json5(out / "camera.json5")["connect"]
    assert (out / "daemon.json5").read_text().startswith("// flexstate keys: role daemon")


def test_renew_without_the_ca_key_says_what_it_needs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447") == 0
    (out / "ca.key").unlink()
    capsys.readouterr()
    assert _keys(out, "--renew", "camera") == 2
    err = capsys.readouterr().err
    assert "no ca.key" in err and "bring it back" in err and err.count("\n") == 1
    assert main(["keys", str(tmp_path / "x")]) == 2
    assert "--router ENDPOINT is needed" in capsys.readouterr().err


def test_the_watch_warns_within_30_days_errs_once_expired_and_wakes_at_expiry(tmp_path: Path) -> None:
    from flexstate_service.security import CertificateWatch, certificates_of

    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447", "--days", "40") == 0
    certs = certificates_of(zenoh.Config.from_file(str(out / "camera.json5")))
    assert sorted(c.what for c in certs) == ["the CA certificate", "this role's certificate"]
    role = next(c for c in certs if c.what == "this role's certificate")
    now = [role.not_after - dt.timedelta(days=35)]
    watch = CertificateWatch(certs, clock=lambda: now[0])
    assert watch.problems() == []
    assert 4.9 * 86400 < watch._next_wait() <= 86400.0 or watch._next_wait() == 86400.0
    now[0] = role.not_after - dt.timedelta(days=10)
    (level, text), = watch.problems()
    assert level == "warning" and "in 10 days" in text and "--renew camera" in text
    assert watch._next_wait() == 86400.0
    now[0] = role.not_after - dt.timedelta(hours=2)
    assert 7000 < watch._next_wait() < 7300          # wakes when it expires, not a day later
    now[0] = role.not_after + dt.timedelta(seconds=5)
    (level, text), = watch.problems()
    assert level == "error" and "expired on" in text
    assert [s["expired"] for s in watch.summary() if s["what"] == "this role's certificate"] == [True]
    with pytest.raises(FlexstateError, match="expired on .* --renew camera"):
        watch.check()


def test_serve_with_an_expired_certificate_says_so_in_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447") == 0
    now = dt.datetime.now(dt.UTC)
    _reissue(out, "daemon", now - dt.timedelta(days=30), now - dt.timedelta(days=1))
    r = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "serve", "--zenoh-config",
                        str(out / "daemon.json5")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    (line,) = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert "this role's certificate (flexstate-daemon) expired on" in line and "--renew daemon" in line
    assert "Unable to connect" not in r.stderr


def test_a_client_can_say_what_its_role_lacks_before_the_router_drops_it(tmp_path: Path) -> None:
    from flexstate_service.security import config_role, role_lacks

    out = tmp_path / "k"
    assert _keys(out, "--router", "tls/127.0.0.1:7447", "--prefix", "lab") == 0
    conf = {r: zenoh.Config.from_file(str(out / f"{r}.json5")) for r in ROLES}
    assert {r: config_role(c) for r, c in conf.items()} == {r: r for r in ROLES}
    assert role_lacks(conf["viewer"], "lab", "publish", "frames") == (
        "this is the viewer's configuration (certificate CN flexstate-viewer): the router's rules do not "
        "let it publish frames (only the camera and replay may)")
    assert "do not let it receive frames (only the daemon may)" in role_lacks(conf["replay"], "lab", "subscribe", "frames")
    assert role_lacks(conf["replay"], "lab", "publish", "frames") is None
    assert role_lacks(conf["camera"], "lab", "publish", "episode") is None
    assert role_lacks(zenoh.Config(), "lab", "publish", "frames") is None      # no certificate: not ours to say
