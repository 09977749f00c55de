"""``flexstate query``: one answer from the queryables, as JSON; a clear failure otherwise."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import zenoh
from standin_daemon import StandInDaemon, free_endpoint, peer_config, send_episode, wait_until

from flexstate_clients import wire
from flexstate_service.cli import main


def test_status_prints_the_daemons_counters(standin: StandInDaemon, capsys) -> None:
    frames = np.full((7, 8, 8), 100, np.uint8)
    with zenoh.open(peer_config(connect=standin.endpoint)) as cam:
        send_episode(cam, standin.keys, "ep-q", frames, label="fold_ok")
        # Closing a session right after put may drop what is still queued: wait first.
        wait_until(lambda: standin.counters["decisions"] == 2, what="the final decision")
    assert main(["query", "status", "-e", standin.endpoint]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["cam"] == "cam0" and status["model_id"] == "standin"
    assert status["counters"] == standin.counters
    assert status["counters"]["processed"] == 7


def test_belief_prints_the_latest_belief(standin: StandInDaemon, capsys) -> None:
    frames = np.stack([np.full((4, 6), v, np.uint8) for v in (10, 20, 204)])
    with zenoh.open(peer_config(connect=standin.endpoint)) as cam:
        send_episode(cam, standin.keys, "ep-b", frames, seq0=100)
        wait_until(lambda: standin.counters["processed"] == 3, what="three processed frames")
    assert main(["query", "belief", "--compact", "-e", standin.endpoint]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # --compact: one line
    belief = json.loads(out)
    assert belief["episode"] == "ep-b" and belief["seq"] == 102 and belief["frame"] == 2
    assert belief["posterior"][0] == 204 / 255


def test_an_error_reply_is_a_clear_error(standin: StandInDaemon, capsys) -> None:
    # The stand-in has no belief before any frame and says so with an error reply.
    assert main(["query", "belief", "-e", standin.endpoint, "--timeout", "2"]) == 2
    err = capsys.readouterr().err
    assert "answered with an error: no belief yet" in err


def test_every_camera_answers_with_cam_star(capsys) -> None:
    ep0, ep1 = free_endpoint(), free_endpoint()
    with StandInDaemon(ep0, cam="left"), StandInDaemon(ep1, cam="right"):
        assert main(["query", "status", "--cam", "*", "-e", ep0, "-e", ep1]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [json.loads(x)["cam"] for x in lines] == ["left", "right"]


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
