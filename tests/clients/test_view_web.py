"""``flexstate view``'s server side: the SSE framing, the state the page is fed from (what a
page gets first, then only what changed), the HTTP server on a real socket, and the Zenoh
side against real sessions on a loopback endpoint."""

from __future__ import annotations

import base64
import http.client
import json
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from daemon_helpers import peer_config

from flexstate.config import FeatureConfig
from flexstate_clients import view, wire
from flexstate_clients.zenoh_args import free_port
from flexstate_service.preview import PreviewEncoder

ACTIONS = ["fold_ok", "fold_fail"]


def parse_sse(raw: str) -> list[tuple[str, str]]:
    """(event, data) for every event in ``raw`` (the page's EventSource rules, in short)."""
    out = []
    for block in raw.split("\n\n"):
        ev, data = "message", []
        for line in block.split("\n"):
            if line.startswith(":") or not line:
                continue
            name, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if name == "event":
                ev = value
            elif name == "data":
                data.append(value)
        if data:
            out.append((ev, "\n".join(data)))
    return out


def belief(episode: str, frame: int, p0: float, cam: str = "cam0", decision: Any = None) -> dict[str, Any]:
    return wire.belief_msg(cam=cam, episode=episode, frame=frame, seq=frame, t_capture_ns=1_000_000 * frame,
                           t_publish_ns=1_000_000 * frame + 2_000_000, missing=False, map_state=1,
                           state_posterior=[0.25, 0.5, 0.25], actions=ACTIONS, log_likelihood=[-1.0, -2.0],
                           posterior=[p0, 1 - p0], decision=decision, n_processed=frame + 1)


def decision(episode: str, kind: str, action: str, label: str | None, t: int = 5) -> dict[str, Any]:
    return wire.decision_msg(cam="cam0", episode=episode, kind=kind, action=action, probability=0.93,
                             posterior={"fold_ok": 0.93, "fold_fail": 0.07}, frame=110, first_frame=100,
                             n_processed=4, t_capture_ns=1_000_000_000, t_publish_ns=1_000_000_000 + t * 1_000_000,
                             reason="early" if kind == "early" else "end", label=label)


def status(uptime: float, received: int, processed: int, cam: str = "cam0") -> dict[str, Any]:
    counters = dict.fromkeys(wire.COUNTERS, 0)
    counters.update(received=received, processed=processed)
    return wire.status_msg(cam=cam, uptime_s=uptime, model_id="m123", actions=ACTIONS, config={"stride": 1},
                           source={"state": "running"}, episode={"id": "e1", "label": "fold_ok"},
                           counters=counters)


# -- SSE framing --------------------------------------------------------------------------
def test_an_event_is_its_name_one_data_line_per_line_and_a_blank_line() -> None:
    assert view.sse_event("update", {"a": 1}) == b'event: update\ndata: {"a":1}\n\n'
    assert view.sse_event("x", "one\ntwo", event_id=3) == b"event: x\nid: 3\ndata: one\ndata: two\n\n"
    raw = (view.sse_event("a", {"t": "x\ny", "n": [1, 2]}) + b": keep-alive\n\n" + view.sse_event("b", "l1\nl2")).decode()
    assert parse_sse(raw) == [("a", '{"t":"x\\ny","n":[1,2]}'), ("b", "l1\nl2")]
    with pytest.raises(ValueError):
        view.sse_event("u", {"p": float("nan")})     # JSON.parse would refuse it on the page


def test_parse_http() -> None:
    assert view.parse_http("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert view.parse_http("[::1]:9000") == ("::1", 9000)
    for bad in ("8080", "host:", ":80", "h:99999", "h:x"):
        with pytest.raises(ValueError):
            view.parse_http(bad)


# -- the state and what a page is sent ----------------------------------------------------
def test_a_page_gets_everything_first_then_only_what_changed() -> None:
    st = view.LiveState("flexstate")
    st.on_alive("cam0", True)
    for f in (100, 101, 102):
        st.on_belief(belief("e1", f, 0.5 + 0.1 * (f - 100)))
    late = view.Cursor()
    cur = view.Cursor()
    u = st.update_since(cur)["cams"]["cam0"]
    assert u["alive"] is True and u["actions"] == ACTIONS
    assert u["trace"]["reset"] and u["trace"]["frames"] == [0, 1, 2] and u["trace"]["episode"] == "e1"
    assert u["trace"]["posteriors"][2] == [0.7, 0.3] and u["belief"]["frame"] == 102
    assert st.update_since(cur) is None                       # nothing new
    st.on_belief(belief("e1", 103, 0.9))
    u = st.update_since(cur)["cams"]["cam0"]
    assert set(u) == {"belief", "actions", "trace"}           # alive did not change: not sent again
    assert not u["trace"]["reset"] and u["trace"]["frames"] == [3] and u["trace"]["posteriors"] == [[0.9, 0.1]]
    # A new episode: a reset, and the last one as the previous (faded) trace.
    st.on_belief(belief("e2", 200, 0.2))
    u = st.update_since(cur)["cams"]["cam0"]
    assert u["trace"]["reset"] and u["trace"]["episode"] == "e2" and u["trace"]["frames"] == [0]
    assert u["previous"]["episode"] == "e1" and u["previous"]["frames"] == [0, 1, 2, 3]
    # A page that connects now gets the whole of it at once.
    u = st.update_since(late)["cams"]["cam0"]
    assert u["trace"]["episode"] == "e2" and u["previous"]["frames"] == [0, 1, 2, 3]


def test_the_same_episode_id_starting_over_is_a_new_trace() -> None:
    st = view.LiveState("p")
    for f in (10, 11, 12, 3, 4):          # a sender that began anew with the same id
        st.on_belief(belief("same", f, 0.5))
    u = st.snapshot()["cams"]["cam0"]
    assert u["trace"]["frames"] == [0, 1] and u["previous"]["frames"] == [0, 1, 2]


def test_decisions_say_whether_they_were_right_and_count_once() -> None:
    st = view.LiveState("p")
    st.on_belief(belief("e1", 100, 0.9, decision={"action": "fold_ok", "probability": 0.93, "frame": 110}))
    st.on_decision(decision("e1", "early", "fold_ok", "fold_ok"))
    st.on_decision(decision("e1", "early", "fold_ok", "fold_ok"))        # history and live overlap
    st.on_decision(decision("e1", "final", "fold_fail", "fold_ok", t=9))
    st.on_decision(decision("e2", "final", "fold_fail", None, t=12))
    rows = st.snapshot()["cams"]["cam0"]["decisions"]
    assert [(r["episode"], r["kind"], r["correct"]) for r in rows] == [
        ("e1", "early", True), ("e1", "final", False), ("e2", "final", None)]
    assert rows[0]["frame_in_episode"] == 10 and rows[0]["latency_ms"] == 5.0 and rows[0]["probability"] == 0.93
    trace = st.snapshot()["cams"]["cam0"]["trace"]
    assert trace["label"] == "fold_ok" and trace["decision_frame"] == 10


def test_labels_from_the_start_and_a_told_outcome_say_right_or_wrong_and_are_tallied() -> None:
    st = view.LiveState("p")
    # The sender's start (subscribed by the view) names the sequence and carries its label.
    st.on_episode("cam0", wire.check_episode_msg(wire.episode_msg("start", "e1", 5, label="fold_ok", name="ok/seq3")))
    st.on_belief(belief("e1", 100, 0.9, decision={"action": "fold_ok", "probability": 0.93, "frame": 110}))
    trace = st.snapshot()["cams"]["cam0"]["trace"]
    assert (trace["label"], trace["name"], trace["decision"], trace["correct"]) == ("fold_ok", "ok/seq3", "fold_ok", True)
    st.on_decision(decision("e1", "early", "fold_ok", None))                 # the daemon's copy had no label
    st.on_decision(decision("e2", "early", "fold_fail", None, t=7))
    st.on_decision(decision("e3", "early", "unknown", "fold_ok", t=8))      # novel: abstained
    cur = view.Cursor()
    u = st.update_since(cur)["cams"]["cam0"]
    assert [(r["episode"], r["label"], r["correct"], r["name"]) for r in u["decisions"]] == [
        ("e1", "fold_ok", True, "ok/seq3"), ("e2", None, None, None), ("e3", "fold_ok", None, None)]
    assert u["tally"]["early"] == {"right": 1, "wrong": 0, "abstained": 1, "unlabelled": 1}
    # Told outcomes: e2's label arrives after its decision; e1's outcome overrides its start.
    st.on_outcome("cam0", wire.check_outcome(wire.pack({"v": 1, "episode": "e2", "label": "fold_ok"})))
    st.on_outcome("cam0", wire.check_outcome(wire.pack({"v": 1, "episode": "e1", "label": "fold_fail", "t_ns": 9})))
    u = st.update_since(cur)["cams"]["cam0"]
    assert [(r["label"], r["label_from"], r["correct"]) for r in u["decisions"]] == [
        ("fold_fail", "outcome", False), ("fold_ok", "outcome", False), ("fold_ok", "decision", None)]
    assert u["tally"]["early"] == {"right": 0, "wrong": 2, "abstained": 1, "unlabelled": 0}
    assert u["tally"]["outcomes"] == 2 and u["trace_head"]["correct"] is False
    # The daemon's label (a status answer, a later decision) does not undo a told outcome.
    st.on_status(status(1.0, 10, 5) | {"episode": {"id": "e1", "label": "fold_ok"}})
    st.on_decision(decision("e1", "final", "fold_ok", "fold_ok", t=20))
    rows = st.snapshot()["cams"]["cam0"]["decisions"]
    assert rows[-1]["label"] == "fold_fail" and rows[-1]["correct"] is False
    for bad in ({"v": 1, "episode": "", "label": "x"}, {"v": 1, "episode": "e", "label": 3},
                {"v": 1, "episode": "e", "label": "x", "t_ns": -1}, {"v": 2, "episode": "e", "label": "x"}):
        with pytest.raises(wire.WireError):
            wire.check_outcome(wire.pack(bad))


def test_the_preview_mask_reaches_the_page_bit_packed() -> None:
    from flexstate_service.preview import pack_mask

    st = view.LiveState("p")
    frame = np.zeros((64, 64), np.uint8)
    frame[20:40, 10:50] = 200
    layers = {"change": frame[::2, ::2] > 0, "bright": np.zeros((32, 32), bool)}
    enc = PreviewEncoder("cam0", FeatureConfig(n_keypoints=16, min_edge_points=8))
    st.on_preview(wire.check_preview(wire.pack(enc.encode(frame, 1, 2, layers))))
    m = st.snapshot()["cams"]["cam0"]["preview"]["mask"]
    assert m["size"] == [32, 32] and m["layers"] == ["change", "bright"]
    assert base64.b64decode(m["bits"]) == pack_mask(layers)["bits"]
    st.on_preview(wire.check_preview(wire.pack(enc.encode(frame, 2, 3))))   # the paper method: none
    assert "mask" not in st.snapshot()["cams"]["cam0"]["preview"]


def test_status_rates_and_latency_percentiles() -> None:
    now = [100.0]
    st = view.LiveState("p", clock=lambda: now[0], wall=lambda: 5000.0)
    for f in range(100):
        st.on_belief(belief("e1", f, 0.5))        # capture -> publish 2 ms each
    st.on_status(status(10.0, 1000, 500))
    s = st.snapshot()["cams"]["cam0"]["status"]
    assert s["rates"] == {} and s["counters"]["received"] == 1000 and s["p99_ms"] == 2.0
    assert s["started_ms"] == 4_990_000 and s["episode"] == "e1" and s["label"] == "fold_ok"
    now[0] += 60.0                                 # the beliefs are out of the latency window now
    st.on_status(status(12.0, 3000, 1500))
    s = st.snapshot()["cams"]["cam0"]["status"]
    assert s["rates"]["received"] == 1000.0 and s["rates"]["processed"] == 500.0 and s["rates"]["dropped"] == 0
    assert s["p99_ms"] is None and s["latency_n"] == 0


def test_given_cameras_are_shown_and_the_others_ignored() -> None:
    st = view.LiveState("p", ["left"])
    st.on_belief(belief("e", 1, 0.5, cam="right"))
    st.on_alive("right", True)
    snap = st.snapshot()["cams"]
    assert set(snap) == {"left"} and snap["left"]["alive"] is False


# -- the HTTP server on a real socket -----------------------------------------------------
@pytest.fixture
def server():
    st = view.LiveState("flexstate")
    stopping = threading.Event()
    srv = view.make_server(st, "127.0.0.1", free_port(), stopping=stopping)
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield st, srv.server_address[1]
    stopping.set()
    srv.shutdown()
    srv.server_close()


def test_the_page_and_its_files_are_served_from_the_package(server) -> None:
    _, port = server
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    for path, kind, needle in (("/", "text/html", b'src="/view.js"'), ("/view.js", "text/javascript", b"EventSource"),
                               ("/view.css", "text/css", b".cam")):
        conn.request("GET", path)
        r = conn.getresponse()
        body = r.read()
        assert r.status == 200 and r.getheader("Content-Type").startswith(kind) and needle in body, path
        assert b"http://" not in body and b"https://" not in body    # nothing from the internet
    conn.request("GET", "/nope")
    r = conn.getresponse()
    assert r.status == 404 and r.read()


def test_the_event_stream_pushes_what_arrives(server) -> None:
    st, port = server
    sock = socket.create_connection(("127.0.0.1", port), timeout=20)
    sock.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n".encode())
    buf = b""

    def read_until(pred) -> list[tuple[str, str]]:
        nonlocal buf
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            head, sep, body = buf.partition(b"\r\n\r\n")
            events = parse_sse(body.decode()) if sep else []
            if pred(events):
                return events
            buf += sock.recv(65536)
        raise AssertionError(f"not in the stream within 20 s: {buf[-2000:]!r}")

    try:
        events = read_until(lambda ev: any(e == "hello" for e, _ in ev))
        head = buf.split(b"\r\n\r\n", 1)[0].decode()
        assert head.startswith("HTTP/1.1 200") and "Content-Type: text/event-stream" in head
        assert b"retry: 1000" in buf
        st.on_alive("cam0", True)
        st.on_belief(belief("e1", 5, 0.75))
        events = read_until(lambda ev: any(e == "update" and '"posterior":[0.75,0.25]' in d for e, d in ev))
        update = json.loads([d for e, d in events if e == "update"][-1])
        cam = update["cams"]["cam0"]
        assert cam["belief"]["episode"] == "e1" and cam["trace"]["frames"][-1] == 0
        n_before = len(events)
        st.on_belief(belief("e1", 6, 0.8))
        events = read_until(lambda ev: len(ev) > n_before)
        last = json.loads(events[-1][1])["cams"]["cam0"]
        assert last["trace"]["frames"] == [1] and not last["trace"]["reset"]   # only what changed
    finally:
        sock.close()


# -- the Zenoh side -----------------------------------------------------------------------
def test_the_view_session_follows_cameras_over_zenoh() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = wire.Keys("fstview", "camA")
    st = view.LiveState("fstview")

    def on_status(query: zenoh.Query) -> None:
        query.reply(keys.status, wire.pack(status(3.0, 10, 5, cam="camA")))

    def wait_for(pred, what: str) -> dict[str, Any]:
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:
            snap = st.snapshot()["cams"].get("camA", {})
            if pred(snap):
                return snap
            time.sleep(0.05)
        raise AssertionError(f"{what} within 30 s: {st.snapshot()}")

    frame = np.zeros((64, 64), np.uint8)
    frame[20:40, 10:50] = 200
    preview = PreviewEncoder("camA", FeatureConfig(n_keypoints=16, min_edge_points=8)).encode(frame, 4, 99)
    with zenoh.open(peer_config(listen=endpoint)) as daemon_side, \
            zenoh.open(peer_config(connect=endpoint)) as viewer:
        vs = view.ViewSession(viewer, st, period_s=0.2)
        try:
            token = daemon_side.liveliness().declare_token(keys.alive)
            queryable = daemon_side.declare_queryable(keys.status, on_status)
            wait_for(lambda c: c.get("alive") is True, "the camera alive")
            wait_for(lambda c: c.get("status", {}).get("model_id") == "m123", "a status answer")
            t_end = time.monotonic() + 30
            while time.monotonic() < t_end and not st.snapshot()["cams"]["camA"].get("preview"):
                daemon_side.put(keys.belief, wire.pack(belief("e9", 1, 0.6, cam="camA")))
                daemon_side.put(keys.preview, wire.pack(preview))
                daemon_side.put(keys.belief, b"\x93garbage")        # counted, not shown
                time.sleep(0.1)
            c = wait_for(lambda c: c.get("preview") and c.get("belief"), "a belief and a preview")
            assert c["preview"]["src"].startswith("data:image/jpeg;base64,") and c["preview"]["seq"] == 4
            assert c["preview"]["points"] == preview["points"] and c["belief"]["episode"] == "e9"
            assert st.bad > 0
            # The labels: a sender's start and a told outcome, camera from the key.
            t_end = time.monotonic() + 30
            while time.monotonic() < t_end and not any(
                    r["label_from"] == "outcome" for r in st.snapshot()["cams"]["camA"].get("decisions", [])):
                daemon_side.put(keys.episode, wire.episode_msg("start", "e9", 1, label="fold_fail", name="s9"))
                daemon_side.put(keys.decision, wire.pack({**decision("e9", "early", "fold_ok", None), "cam": "camA"}))
                daemon_side.put(f"{keys.prefix}/{keys.cam}/outcome", wire.pack({"v": 1, "episode": "e9", "label": "fold_ok"}))
                time.sleep(0.1)
            row = st.snapshot()["cams"]["camA"]["decisions"][-1]
            assert (row["name"], row["label"], row["correct"]) == ("s9", "fold_ok", True)
            token.undeclare()
            wait_for(lambda c: c.get("alive") is False, "the camera gone")
            queryable.undeclare()
        finally:
            vs.close()


def test_the_command_says_what_is_wrong_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    from flexstate_service.cli import main

    assert main(["view", "--http", "8080"]) == 2
    assert "--http '8080': use HOST:PORT" in capsys.readouterr().err
    assert main(["view", "--cam", "a/b"]) == 2
    assert "one key chunk" in capsys.readouterr().err
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["view", "--http", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert f"cannot serve on 127.0.0.1:{port}" in err and err.count("\n") == 1


def test_the_tally_is_kept_in_step_and_forgets_the_oldest_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(view.state, "EPISODES_KEPT", 3)
    st = view.LiveState("p")
    for i in range(6):
        ep = f"e{i}"
        st.on_episode("cam0", {"v": 1, "kind": "start", "episode": ep, "label": "fold_ok" if i % 2 else None})
        st.on_decision(decision(ep, "early", "fold_ok", None, t=i))
        if i == 5:
            st.on_outcome("cam0", {"v": 1, "episode": ep, "label": "fold_fail"})
    c = st.cams["cam0"]
    assert list(c.episodes) == ["e3", "e4", "e5"]
    # e3: fold_ok right; e4: no label; e5: told fold_fail, wrong
    assert c.tally()["early"] == {"right": 1, "wrong": 1, "abstained": 0, "unlabelled": 1}
    assert c.tally()["final"] == {"right": 0, "wrong": 0, "abstained": 0, "unlabelled": 0}


# -- the reducer is pure ------------------------------------------------------------------
def test_the_state_reducer_has_no_sockets_threads_or_zenoh() -> None:
    import ast
    import inspect

    source = inspect.getsource(view.state)
    tree = ast.parse(source)
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree)
                 if isinstance(n, ast.ImportFrom) and n.module and not n.level}
    assert not imported & {"zenoh", "http", "socket", "socketserver", "selectors", "asyncio"}, imported
    assert "Thread(" not in source


def test_messages_through_a_running_view_give_the_state_the_reducer_gives_them() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = wire.Keys("fstpure", "camP")
    live, alone = view.LiveState("fstpure"), view.LiveState("fstpure")
    steps = [   # (key, bytes on the wire, what the same message does to the reducer alone)
        (keys.belief, wire.pack(b := belief("e1", 100, 0.6, cam="camP")), lambda m=b: alone.on_belief(m)),
        (keys.belief, wire.pack(b := belief("e1", 101, 0.8, cam="camP",
                                            decision={"action": "fold_ok", "probability": 0.9, "frame": 101})),
         lambda m=b: alone.on_belief(m)),
        (keys.episode, e := wire.episode_msg("start", "e1", 5, label="fold_ok", name="seq1"),
         lambda m=e: alone.on_episode("camP", wire.check_episode_msg(m))),
        (keys.decision, wire.pack(d := {**decision("e1", "early", "fold_ok", None), "cam": "camP"}),
         lambda m=d: alone.on_decision(wire.check_decision(wire.pack(m)))),
        (keys.outcome, o := wire.outcome_msg("e1", "fold_fail"),
         lambda m=o: alone.on_outcome("camP", wire.check_outcome(m))),
        (keys.belief, wire.pack(b := belief("e2", 200, 0.3, cam="camP")), lambda m=b: alone.on_belief(m)),
    ]

    def shown(st: view.LiveState) -> dict[str, Any]:
        out = json.loads(st.to_json(st.snapshot()))
        del out["zenoh"]      # whether the view's own session is linked: not the messages'
        return out

    def settle(what: str) -> None:
        t_end = time.monotonic() + 15
        while shown(live) != shown(alone):
            assert time.monotonic() < t_end, f"{what}: {shown(live)} != {shown(alone)}"
            time.sleep(0.02)

    stopping = threading.Event()
    srv = view.make_server(live, "127.0.0.1", free_port(), stopping=stopping)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    with zenoh.open(peer_config(listen=endpoint)) as daemon_side, \
            zenoh.open(peer_config(connect=endpoint)) as viewer:
        vs = view.ViewSession(viewer, live, period_s=0.2)
        try:
            token = daemon_side.liveliness().declare_token(keys.alive)
            alone.on_alive("camP", True)
            settle("the camera alive")       # the view's subscribers reach the daemon side by now
            for i, (key, payload, apply) in enumerate(steps):
                daemon_side.put(key, payload)
                apply()
                settle(f"step {i} ({key})")
            conn = http.client.HTTPConnection("127.0.0.1", srv.server_address[1], timeout=10)
            conn.request("GET", "/api/state")
            served = json.loads(conn.getresponse().read())
            conn.close()
            del served["zenoh"]
            assert served == shown(alone) and served["bad"] == 0
            assert served["cams"]["camP"]["decisions"][0]["label_from"] == "outcome"
            token.undeclare()
        finally:
            vs.close()
            stopping.set()
            srv.shutdown()
            srv.server_close()
