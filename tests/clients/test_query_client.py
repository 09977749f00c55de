"""``flexstate query`` against the real daemon (tiny model): one answer from the queryables,
as JSON; a clear failure otherwise."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from daemon_helpers import Collector, DaemonProc, free_endpoint, peer_config, send_sequence

from flexstate.io.persist import load_model
from flexstate_clients import wire
from flexstate_service.cli import main
from synth import ellipse_sequence


def _play(daemon: DaemonProc, frames: np.ndarray, episode: str, **kw) -> dict:
    """Send one episode to the daemon and wait until it has said its final word; its status."""
    col = Collector()
    with daemon.session() as s:
        subs = col.subscribe(s, daemon.keys)
        daemon.status(s)   # the answer comes after our subscriber declarations were seen
        send_sequence(s, daemon.keys, frames, episode, **kw)
        assert col.wait_final(episode) is not None, daemon.log()[-2000:]
        st = daemon.wait_status(s, lambda st: st["counters"]["pending"] == 0)
        for sub in subs:
            sub.undeclare()
    return st


def test_status_prints_the_daemons_counters(daemon: DaemonProc, capsys) -> None:
    frames = ellipse_sequence("widen", 7, seed=3)
    st = _play(daemon, frames, "ep-q", label="widen")
    args = ["query", "status", "-e", daemon.endpoint, "--prefix", daemon.prefix]
    assert main(args) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["cam"] == "cam0" and status["model_id"] == load_model(daemon.model_path).model_id
    assert status["counters"] == st["counters"]     # nothing happened in between
    assert status["counters"]["processed"] == 4 and status["counters"]["decimated"] == 3   # stride 2


def test_belief_prints_the_latest_belief(daemon: DaemonProc, capsys) -> None:
    frames = ellipse_sequence("heighten", 5, seed=4)
    _play(daemon, frames, "ep-b", seq0=100)
    assert main(["query", "belief", "--compact", "-e", daemon.endpoint, "--prefix", daemon.prefix]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # --compact: one line
    belief = json.loads(out)
    assert belief["episode"] == "ep-b" and belief["seq"] == 104 and belief["frame"] == 104
    model = load_model(daemon.model_path)   # the daemon's answer is the model's, offline
    want = model.classify_frames(frames[::model.stride], rng=np.random.default_rng(model.seed))
    assert belief["posterior"] == pytest.approx(want.trace[-1].tolist(), rel=1e-9, abs=1e-12)


def test_an_error_reply_is_a_clear_error(capsys) -> None:
    # The daemon never answers with an error; a queryable that does stands in for one that
    # would, so the client's handling of it is seen.
    endpoint = free_endpoint()
    keys = wire.Keys(wire.DEFAULT_PREFIX, wire.DEFAULT_CAM)
    with zenoh.open(peer_config(listen=endpoint)) as s:
        q = s.declare_queryable(keys.belief, lambda query: query.reply_err(b"no belief yet"))
        assert main(["query", "belief", "-e", endpoint, "--timeout", "2"]) == 2
        q.undeclare()
    err = capsys.readouterr().err
    assert "answered with an error: no belief yet" in err


def test_every_camera_answers_with_cam_star(daemon_factory, capsys) -> None:
    left = daemon_factory(cam="left")
    right = daemon_factory(cam="right", prefix=left.prefix)
    assert main(["query", "status", "--cam", "*", "--prefix", left.prefix,
                 "-e", left.endpoint, "-e", right.endpoint]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sorted(json.loads(x)["cam"] for x in lines) == ["left", "right"]


def test_no_daemon_is_exit_3_with_a_message_not_a_hang() -> None:
    endpoint = free_endpoint()  # nobody listens there
    proc = subprocess.run(
        [sys.executable, "-m", "flexstate_service.cli", "query", "status", "-e", endpoint,
         "--timeout", "0.5"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 3
    assert "no daemon answered on flexstate/cam0/status within 0.5 s" in proc.stderr
    assert endpoint in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_bad_camera_id_is_a_usage_error(capsys) -> None:
    assert main(["query", "status", "--cam", "a/b", "--timeout", "0.2"]) == 2
    assert "one key chunk" in capsys.readouterr().err


def test_an_answer_with_a_bytes_key_is_a_clear_error(capsys) -> None:
    # A foreign queryable on the status key: its map has a bytes key, which json.dumps
    # cannot print (it ended `flexstate query` with a TypeError).
    endpoint = free_endpoint()
    keys = wire.Keys(wire.DEFAULT_PREFIX, "odd")
    status = {"v": 1, "cam": "odd", "uptime_s": 1.0, "model_id": "m", "actions": ["a"],
              "config": {b"stride": 1}, "source": {}, "episode": None,
              "counters": dict.fromkeys(wire.COUNTERS, 0)}
    with zenoh.open(peer_config(listen=endpoint)) as s:
        q = s.declare_queryable(keys.status, lambda query: query.reply(keys.status, wire.pack(status)))
        assert main(["query", "status", "--cam", "odd", "-e", endpoint, "--timeout", "3"]) == 2
        q.undeclare()
    captured = capsys.readouterr()
    assert "map key b'stride' is not a string" in captured.err and captured.out == ""
