"""``flexstate view`` against hostile or broken input: one camera's bad message never blinds
the others, the page answers only the host names it was started for (DNS rebinding), any id
on the wire does not make a camera, and connections are bounded and time out. Real HTTP on
a loopback socket, real Zenoh sessions on a loopback endpoint."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from daemon_helpers import peer_config
from test_view_web import belief, decision, parse_sse, status

from flexstate_clients import view, wire
from flexstate_clients.zenoh_args import free_port


@pytest.fixture
def served() -> Iterator[tuple[view.LiveState, Any]]:
    """A LiveState, its HTTP server on a free loopback port; yields (state, start)."""
    servers: list[Any] = []
    stopping = threading.Event()

    def start(st: view.LiveState, **kw: Any) -> int:
        srv = view.make_server(st, "127.0.0.1", free_port(), stopping=stopping, **kw)
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        servers.append(srv)
        return srv.server_address[1]

    yield start
    stopping.set()
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def get(port: int, path: str, host: str | None = None, timeout: float = 5.0) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.putrequest("GET", path, skip_host=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
        conn.endheaders()
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def read_events(port: int, until: Any, timeout: float = 15.0) -> list[tuple[str, str]]:
    """The /events stream's events until ``until(events)`` holds (AssertionError otherwise)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        buf, t_end = b"", time.monotonic() + timeout
        while time.monotonic() < t_end:
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk
            events = parse_sse(buf.partition(b"\r\n\r\n")[2].decode())
            if until(events):
                return events
    raise AssertionError(f"not in the stream: {buf[-1500:]!r}")


# -- one camera's bad message -------------------------------------------------------------
def test_one_cameras_nan_never_blinds_the_others_over_zenoh_and_http(served) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = view.LiveState("fstg")
    port = served(st)
    bad_key, good_key = wire.Keys("fstg", "bad"), wire.Keys("fstg", "good")
    with zenoh.open(peer_config(listen=endpoint)) as pub, zenoh.open(peer_config(connect=endpoint)) as sub:
        vs = view.ViewSession(sub, st, period_s=5.0)
        try:
            def arrived() -> bool:
                bad = st.cams.get("bad")
                return ("good" in st.cams and st.bad > 0 and bad is not None and bad.belief is not None
                        and len(bad.decisions) > 0)

            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and not arrived():
                # A NaN probability, a foreign field NaN inside a belief's decision, a
                # non-string reason: the first is refused, the others pass and are cleaned.
                pub.put(bad_key.decision, wire.pack({**decision("e1", "early", "fold_ok", None), "cam": "bad",
                                                     "probability": float("nan")}))
                pub.put(bad_key.belief, wire.pack(belief("e1", 3, 0.6, cam="bad", decision={
                    "action": "fold_ok", "probability": 0.9, "frame": 3, "x": float("nan")})))
                pub.put(bad_key.decision, wire.pack({**decision("e1", "final", "fold_ok", None, t=7), "cam": "bad",
                                                     "reason": float("inf")}))
                pub.put(good_key.belief, wire.pack(belief("g1", 1, 0.75, cam="good")))
                time.sleep(0.1)
        finally:
            vs.close()
    assert st.bad > 0                      # the NaN decision was refused, counted
    events = read_events(port, lambda ev: any(e == "update" for e, _ in ev))
    update = json.loads([d for e, d in events if e == "update"][0])
    assert update["cams"]["good"]["belief"]["posterior"] == [0.75, 0.25]
    bad = update["cams"]["bad"]
    assert bad["belief"]["decision"] == {"action": "fold_ok", "probability": 0.9, "frame": 3}
    assert all(r["reason"] is None and r["probability"] == 0.93 for r in bad["decisions"])
    code, body = get(port, "/api/state")
    assert code == 200 and set(json.loads(body)["cams"]) == {"bad", "good"}


def test_a_camera_that_cannot_be_json_is_left_out_and_the_others_sent() -> None:
    st = view.LiveState("p")
    st.on_belief(belief("e", 1, 0.5, cam="a"))
    st.on_belief(belief("e", 1, 0.5, cam="b"))
    st.cams["a"].belief["posterior"] = [float("nan")]     # whatever no check foresaw
    st.cams["a"].belief_rev += 1
    out = json.loads(st.to_json(st.snapshot()))
    assert set(out["cams"]) == {"b"} and out["unshowable"] == 1 and out["prefix"] == "p"


# -- DNS rebinding ------------------------------------------------------------------------
def test_only_the_hosts_the_view_was_started_for_are_answered(served) -> None:
    st = view.LiveState("p")
    st.on_belief(belief("secret-episode", 1, 0.5))
    port = served(st, allow_hosts=["view.lab"])
    for host in ("attacker.example", f"attacker.example:{port}", "127.0.0.1.attacker.example", "localhost.evil"):
        for path in ("/api/state", "/", "/events"):
            code, body = get(port, path, host)
            assert code == 421 and b"secret-episode" not in body and b"--allow-host" in body, (host, path)
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "localhost", f"[::1]:{port}", "view.lab",
                 f"VIEW.LAB:{port}", f"{socket.gethostname()}:{port}"):
        code, body = get(port, "/api/state", host)
        assert code == 200 and b"secret-episode" in body, host


# -- cameras ------------------------------------------------------------------------------
def test_episode_messages_make_no_camera_and_the_cameras_are_capped() -> None:
    now = [0.0]
    st = view.LiveState("p", clock=lambda: now[0], max_cams=4, forget_s=60.0)
    for i in range(2000):          # anyone may send starts to any camera id
        st.on_episode(f"c{i}", {"v": 1, "kind": "start", "episode": "e", "label": "fold_ok"})
        now[0] += 0.001
    assert len(st.cams) <= 4 and st.snapshot()["cams"] == {}
    st.on_alive(next(iter(st.cams)), False)      # a token gone of a camera never shown: still none
    assert st.snapshot()["cams"] == {}
    for cam in ("a", "b", "c", "d"):
        st.on_alive(cam, True)
    st.on_belief(belief("e", 1, 0.5, cam="a"))
    assert set(st.snapshot()["cams"]) == {"a", "b", "c", "d"}
    st.on_alive("e", True)         # all four alive: no room
    st.on_belief(belief("e", 1, 0.5, cam="e"))
    assert "e" not in st.cams and st.refused_cams >= 2
    # One goes offline: the next camera takes its place, and the page is told it is gone.
    cur = view.Cursor()
    st.update_since(cur)
    st.on_alive("b", False)
    now[0] += 1
    st.on_alive("e", True)
    u = st.update_since(cur)
    assert set(st.cams) == {"a", "c", "d", "e"} and u["gone"] == ["b"] and u["cams"]["e"]["alive"] is True
    # Silent and offline for forget_s: it leaves.
    st.on_alive("c", False)
    now[0] += 61
    assert st.forget_silent() == 1 and set(st.cams) == {"a", "d", "e"}
    assert st.update_since(cur)["gone"] == ["c"]


def test_the_camera_is_the_keys_not_the_bodys() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = view.LiveState("fstk")
    with zenoh.open(peer_config(listen=endpoint)) as pub, zenoh.open(peer_config(connect=endpoint)) as sub:
        vs = view.ViewSession(sub, st, period_s=5.0)
        try:
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end and "real" not in st.cams:
                for i in range(20):       # bodies naming cameras that are not their key's
                    pub.put("fstk/real/belief", wire.pack(belief("e", 1, 0.5, cam=f"fake{i}")))
                    pub.put("fstk/real/decision", wire.pack({**decision("e", "early", "a", None), "cam": f"f{i}"}))
                pub.put("fstk/real/belief", wire.pack(belief("e", 1, 0.5, cam="real")))
                time.sleep(0.1)
        finally:
            vs.close()
    assert set(st.cams) == {"real"} and st.bad >= 20


def test_max_cams_is_a_flag_and_checked(capsys: pytest.CaptureFixture[str]) -> None:
    from flexstate_service.cli import main

    assert main(["view", "--max-cams", "0"]) == 2
    assert "--max-cams 0: must be at least 1" in capsys.readouterr().err


# -- connections --------------------------------------------------------------------------
def test_idle_connections_are_bounded_and_the_page_is_served_through_them(served) -> None:
    st = view.LiveState("p")
    port = served(st, max_connections=8, max_streams=2, idle_timeout_s=30.0)
    threads_before = threading.active_count()
    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(150)]
    try:
        time.sleep(0.3)
        assert threading.active_count() <= threads_before + 8     # a thread per admitted connection only
        # The page is served at once: a new request takes the place of the longest-idle
        # connection (not a 503 until the idle ones time out, 30 s here).
        for _ in range(5):
            t0 = time.monotonic()
            code, body = get(port, "/")
            assert code == 200 and b"view.js" in body and time.monotonic() - t0 < 2.0
        assert threading.active_count() <= threads_before + 8
    finally:
        for s in idle:
            s.close()
    # Pages (event streams) are bounded on their own, and never closed to make room.
    streams = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(2)]
    try:
        for s in streams:
            s.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
            assert b"200 OK" in s.recv(4096)
        code, body = get(port, "/events")
        assert code == 503 and b"too many pages" in body
        get(port, "/")                   # a request when no connection is idle ...
        for s in streams:                # ... closes no page's stream
            s.settimeout(0.3)
            try:
                assert s.recv(65536) != b""
            except TimeoutError:
                pass
    finally:
        for s in streams:
            s.close()


def test_an_idle_connection_times_out(served) -> None:
    port = served(view.LiveState("p"), idle_timeout_s=0.3)
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        t0 = time.monotonic()
        assert s.recv(100) == b""          # closed by the server, having sent nothing
        assert 0.2 < time.monotonic() - t0 < 3.0


def test_status_fields_no_check_types_reach_the_page_as_strings_or_nothing() -> None:
    st = view.LiveState("p")
    odd = status(1.0, 3, 2, cam="a") | {"source": {"state": float("nan")}, "config": {"stride": "x", "method": 3},
                                        "episode": {"id": "e", "label": float("inf")}}
    odd["counters"]["bad_reasons"] = {"size": float("nan"), "seq": 4}
    st.on_status(odd)
    st.on_status(status(1.0, 3, 2, cam="b") | {"source": "not a map", "episode": [1]})
    out = json.loads(st.to_json(st.snapshot()))
    a = out["cams"]["a"]["status"]
    assert (a["source"], a["stride"], a["method"], a["label"], a["episode"]) == (None, None, None, None, "e")
    assert a["bad_reasons"] == {"seq": 4} and out["unshowable"] == 0
    assert out["cams"]["b"]["status"]["source"] is None
