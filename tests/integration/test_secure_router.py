"""A secured deployment with real processes: `flexstate keys` writes the CA, certificates and
configs; `flexstate router` runs with router.json5 (mutual TLS, access control, default deny);
`flexstate serve` runs with daemon.json5; the tests' sessions use the other roles' configs.

The router and the daemon are shared by the tests of this module (starting a daemon costs
seconds); each test measures the daemon's counters before and after what it does."""

from __future__ import annotations

import json
import re
import signal
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from daemon_helpers import Collector, ellipse_sequence, send_sequence
from router_helpers import (
    flexstate_cli,
    load_json5,
    start_daemon_with,
    start_router,
    status_of,
    wait_status,
)

from flexstate_clients import wire
from flexstate_clients.zenoh_args import free_port

N_FRAMES = 30


class Deployment:
    def __init__(self, keys_dir: Path, port: int, router: Any, daemon: Any) -> None:
        self.dir, self.port, self.router, self.daemon = keys_dir, port, router, daemon
        self.keys = daemon.keys

    def conf(self, role: str) -> zenoh.Config:
        return zenoh.Config.from_file(str(self.dir / f"{role}.json5"))

    def conf_from(self, doc: dict[str, Any], tmp: Path) -> zenoh.Config:
        path = tmp / f"conf-{uuid.uuid4().hex[:6]}.json5"
        path.write_text(json.dumps(doc))
        return zenoh.Config.from_file(str(path))


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory, tiny_model_path: Path) -> Iterator[Deployment]:
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    keys_dir = tmp / "keys"
    made = flexstate_cli("keys", str(keys_dir), "--router", f"tls/127.0.0.1:{port}", "--host", "localhost",
                         "--prefix", "fsecure")
    assert made.returncode == 0, made.stderr
    # Zenoh's access-control log (trace level: each message allowed or denied).
    router = start_router(tmp, "--zenoh-config", str(keys_dir / "router.json5"), port=port,
                          env={"RUST_LOG": "zenoh::net::routing::interceptor=trace"})
    daemon = start_daemon_with(tmp, tiny_model_path, keys_dir / "daemon.json5", "--stride", "1",
                               "--preview-hz", "0", prefix="fsecure")
    try:
        with zenoh.open(zenoh.Config.from_file(str(keys_dir / "controller.json5"))) as s:
            wait_status(s, daemon.keys, proc=daemon.proc, log=daemon.log)
        yield Deployment(keys_dir, port, router, daemon)
    finally:
        assert daemon.stop() == 0, daemon.log()[-3000:]
        assert router.stop() == 0, router.log()[-3000:]


def _frames(seed: int) -> np.ndarray:
    return ellipse_sequence("widen", N_FRAMES, seed=seed)


def _counters(d: Deployment) -> dict[str, Any]:
    with zenoh.open(d.conf("controller")) as s:
        st = wait_status(s, d.keys, timeout=10)
    return st["counters"]


def test_a_camera_s_frames_reach_the_daemon_through_the_secured_router(deployment: Deployment) -> None:
    d = deployment
    before = _counters(d)
    with zenoh.open(d.conf("camera")) as cam, zenoh.open(d.conf("viewer")) as viewer:
        col = Collector()
        subs = col.subscribe(viewer, d.keys)
        time.sleep(0.3)
        send_sequence(cam, d.keys, _frames(1), "cam-ep", label="widen", period_s=0.001)
        final = col.wait_final("cam-ep", timeout=15)
        for s in subs:
            s.undeclare()
    assert final is not None, d.daemon.log()[-3000:]
    assert len(col.beliefs_of("cam-ep")) == N_FRAMES
    after = _counters(d)
    assert after["received"] - before["received"] == N_FRAMES
    assert after["processed"] - before["processed"] == N_FRAMES
    assert after["episodes"] - before["episodes"] == 1


def test_a_viewer_reads_status_and_beliefs_but_its_puts_never_reach_the_daemon(deployment: Deployment) -> None:
    d = deployment
    with zenoh.open(d.conf("viewer")) as viewer, zenoh.open(d.conf("camera")) as cam:
        # It reads: status, the liveliness token, beliefs and decisions as they come.
        assert status_of(viewer, d.keys, 3.0) is not None
        alive = [str(r.ok.key_expr) for r in viewer.liveliness().get(f"{d.keys.prefix}/*/alive", timeout=2)
                 if r.ok is not None]
        assert alive == [d.keys.alive]
        col = Collector()
        subs = col.subscribe(viewer, d.keys)
        time.sleep(0.3)
        send_sequence(cam, d.keys, _frames(2), "seen-by-viewer", label="widen", period_s=0.001)
        assert col.wait_final("seen-by-viewer", timeout=15) is not None
        assert len(col.beliefs_of("seen-by-viewer")) == N_FRAMES
        for s in subs:
            s.undeclare()

        # It writes frames, an episode, an outcome: none reaches the daemon.
        viewer_zid = str(viewer.info.zid())
        before = _counters(d)
        send_sequence(viewer, d.keys, _frames(3), "from-viewer", label="widen", period_s=0.001)
        viewer.put(f"{d.keys.prefix}/{d.keys.cam}/outcome", wire.pack({"v": 1, "episode": "from-viewer",
                                                                        "label": "widen"}))
        viewer.put(d.keys.episode, wire.episode_msg("end", "seen-by-viewer", time.time_ns()))
        # Had they arrived, the daemon would have taken them in within ~0.1 s (the camera's
        # 30 frames above took well under a second end to end).
        time.sleep(1.5)
        after = _counters(d)
    for name in ("received", "episodes", "control_rejected", "bad", "outside_episode", "processed"):
        assert after[name] == before[name], (name, before, after)
    assert "from-viewer" not in d.daemon.log()
    # The router never shows the viewer the daemon's subscribers, so its session holds most
    # of these back; the ones it does send, the router refuses (its access-control log).
    denied = [what for what in ("frames", "episode", "outcome")
              if re.search(rf"{viewer_zid} is unauthorized to Put \(ingress\) on "
                           rf"{d.keys.prefix}/{d.keys.cam}/{what}\b", d.router.log())]
    assert denied, d.router.log()[-3000:]


def _no_cert_conf(d: Deployment, tmp: Path) -> zenoh.Config:
    doc = load_json5(d.dir / "viewer.json5")
    tls = doc["transport"]["link"]["tls"]
    del tls["connect_certificate_base64"], tls["connect_private_key_base64"]
    return d.conf_from(doc, tmp)


def _reads_nothing(conf: zenoh.Config, d: Deployment) -> None:
    """Either the router refuses the session (what Zenoh does today), or nothing answers."""
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return
    with session:
        assert status_of(session, d.keys, 2.0) is None
        assert not [r for r in session.liveliness().get(f"{d.keys.prefix}/**", timeout=1) if r.ok]
        got: list[Any] = []
        sub = session.declare_subscriber(f"{d.keys.prefix}/**", got.append)
        time.sleep(1.0)
        sub.undeclare()
        assert got == []


def test_a_client_without_a_certificate_is_refused(deployment: Deployment, tmp_path: Path) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(_no_cert_conf(deployment, tmp_path))
    _reads_nothing(_no_cert_conf(deployment, tmp_path), deployment)


def test_a_client_signed_by_another_ca_is_refused(deployment: Deployment, tmp_path: Path) -> None:
    d = deployment
    other = tmp_path / "other"
    made = flexstate_cli("keys", str(other), "--router", f"tls/127.0.0.1:{d.port}", "--prefix", "fsecure")
    assert made.returncode == 0, made.stderr
    # The other CA's viewer, trusting our router's CA: the router refuses its certificate.
    doc = load_json5(other / "viewer.json5")
    ours = load_json5(d.dir / "viewer.json5")["transport"]["link"]["tls"]["root_ca_certificate_base64"]
    doc["transport"]["link"]["tls"]["root_ca_certificate_base64"] = ours
    with pytest.raises(zenoh.ZError):
        zenoh.open(d.conf_from(doc, tmp_path))
    _reads_nothing(d.conf_from(doc, tmp_path), d)
    # As written (trusting only its own CA): it refuses our router.
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_file(str(other / "viewer.json5")))


def test_plain_tcp_to_the_router_is_refused(deployment: Deployment) -> None:
    d = deployment
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{d.port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    _reads_nothing(conf, d)


def test_the_controller_opens_episodes_but_cannot_send_frames(deployment: Deployment) -> None:
    d = deployment
    before = _counters(d)
    with zenoh.open(d.conf("controller")) as ctl:
        send_sequence(ctl, d.keys, _frames(4), "from-controller", label="widen", period_s=0.001)
        time.sleep(1.5)
    after = _counters(d)
    # Its start and end arrive (an episode with no frames: counted, decided on nothing) ...
    assert after["episodes"] - before["episodes"] == 1
    # ... its frames do not.
    assert after["received"] == before["received"]


def test_the_router_stops_cleanly_on_sigterm_and_sigint(tmp_path: Path) -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        port = free_port()
        r = start_router(tmp_path, "-l", f"tcp/127.0.0.1:{port}", port=port)
        assert r.stop(sig) == 0, r.log()
        assert "router_stopped" in r.log()


def test_the_router_refuses_a_client_config_and_a_taken_port(deployment: Deployment) -> None:
    d = deployment
    wrong = flexstate_cli("router", "--zenoh-config", str(d.dir / "daemon.json5"))
    assert wrong.returncode == 2
    assert wrong.stderr.strip().splitlines() == [
        f"flexstate router: error: --zenoh-config {d.dir / 'daemon.json5'}: a client-mode configuration, "
        "not a router's (for a deployment made by `flexstate keys`, use its router.json5)"]
    taken = flexstate_cli("router", "--zenoh-config", str(d.dir / "router.json5"))
    assert taken.returncode == 2
    err = taken.stderr.strip().splitlines()[-1]
    assert err.startswith("flexstate router: error: cannot start the router:") and "in use" in err
    assert ".rs:" not in err


def test_a_renewed_role_gets_through_and_a_router_near_expiry_warns(deployment: Deployment, tmp_path: Path) -> None:
    import shutil

    d = deployment
    keys = tmp_path / "keys"
    shutil.copytree(d.dir, keys)
    renewed = flexstate_cli("keys", str(keys), "--renew", "camera", "--renew", "router", "--days", "3")
    assert renewed.returncode == 0, renewed.stderr
    assert (keys / "camera.pem").read_bytes() != (d.dir / "camera.pem").read_bytes()
    # The renewed camera, same CA: its frames reach the daemon through the running router.
    before = _counters(d)
    with zenoh.open(zenoh.Config.from_file(str(keys / "camera.json5"))) as cam:
        time.sleep(0.3)
        send_sequence(cam, d.keys, _frames(7), "renewed-ep", label="widen", period_s=0.001)
        t_end = time.monotonic() + 15
        while time.monotonic() < t_end and _counters(d)["received"] - before["received"] < N_FRAMES:
            time.sleep(0.1)
    assert _counters(d)["received"] - before["received"] == N_FRAMES
    # A router whose certificate expires in 3 days says so when it starts, and how to renew.
    port = free_port()
    r = start_router(tmp_path, "--zenoh-config", str(keys / "router.json5"), "-l", f"tls/127.0.0.1:{port}", port=port)
    try:
        warned = [ln for ln in r.log().splitlines() if "certificate_expiring" in ln]
    finally:
        assert r.stop() == 0
    assert len(warned) == 1 and "level=warning" in warned[0] and "in 3 days" in warned[0], r.log()
    assert "--renew router" in warned[0]
    # The daemon's status tells how long its certificates last.
    with zenoh.open(d.conf("controller")) as s:
        certs = wait_status(s, d.keys, timeout=10)["certificates"]
    assert sorted(c["what"] for c in certs) == ["the CA certificate", "this role's certificate"]
    assert all(not c["expired"] and c["days_left"] > 300 for c in certs)


def test_the_wrong_roles_config_and_an_unresolvable_listen_name_are_said(deployment: Deployment,
                                                                         tmp_path: Path) -> None:
    d = deployment
    # serve took the router's config (and then routed); a viewer's let it serve nothing.
    for role, says in (("router", "a router-mode configuration, not a daemon's"),
                       ("viewer", "the viewer's configuration (certificate CN flexstate-viewer)")):
        r = flexstate_cli("serve", "--zenoh-config", str(d.dir / f"{role}.json5"), "--prefix", "fsecure",
                          "--cam", "other")
        assert r.returncode == 2, r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert says in line and "daemon.json5" in line, line
    r = flexstate_cli("router", "--zenoh-config", str(d.dir / "camera.json5"))
    assert r.returncode == 2 and "a client-mode configuration" in r.stderr
    # A name the clients use but this host cannot resolve: said, not "is the port taken".
    port = free_port()
    made = flexstate_cli("keys", str(tmp_path / "k"), "--router", f"tls/router.invalid:{port}")
    assert made.returncode == 0, made.stderr
    r = flexstate_cli("router", "--zenoh-config", str(tmp_path / "k" / "router.json5"))
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()[-1]
    assert "the name router.invalid of the listen endpoint" in err and "does not resolve" in err, err
    assert "port taken" not in err and f"-l tls/0.0.0.0:{port}" in err


def test_a_second_daemon_on_a_served_camera_is_refused_through_the_router(deployment: Deployment,
                                                                           tiny_model_path: Path) -> None:
    # The daemon role may see the alive tokens: a second daemon on the camera served refuses.
    d = deployment
    r = flexstate_cli("serve", "--model", str(tiny_model_path), "--zenoh-config", str(d.dir / "daemon.json5"),
                      "--prefix", "fsecure", "--cam", d.keys.cam, "--preview-hz", "0")
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and f"fsecure/{d.keys.cam}: another daemon already serves it" in errors[0]
