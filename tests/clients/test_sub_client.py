"""``flexstate sub``: the live view of beliefs and decisions, text and JSON lines. Against the
real daemon (tiny model) where the test can say what it must show; the text view's bars are
checked against the stand-in, whose posteriors are known frame by frame."""

from __future__ import annotations

import json
import threading

import numpy as np
import zenoh
from daemon_helpers import Collector, DaemonProc, send_sequence
from standin_daemon import StandInDaemon, peer_config, send_episode, wait_until

from flexstate_clients import wire
from flexstate_service.cli import main
from synth import ellipse_sequence


def _run_sub(argv: list[str]) -> tuple[threading.Thread, list[int]]:
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(["sub", *argv])), daemon=True)
    t.start()
    return t, rc


def _frames(values: list[int]) -> np.ndarray:
    return np.stack([np.full((6, 10), v, np.uint8) for v in values])


def _sub_is_listening(session, daemon: DaemonProc) -> None:
    """Wait until the view's belief subscriber is known on the daemon's side of the link (no
    other belief subscriber in ``session`` yet: the probe would match it)."""
    probe = session.declare_publisher(daemon.keys.belief)
    wait_until(lambda: probe.matching_status.matching, timeout=20, what="the view's subscriber")
    probe.undeclare()
    daemon.status(session)   # and the daemon's subscribers known on ours before frames go


def test_json_lines_carry_every_belief_and_both_decisions(daemon: DaemonProc, capsys) -> None:
    frames = ellipse_sequence("widen", 40, seed=501)
    t, rc = _run_sub(["-e", daemon.endpoint, "--prefix", daemon.prefix, "--json", "--count", "2",
                      "--duration", "30"])
    col = Collector()
    with daemon.session() as s:
        _sub_is_listening(s, daemon)           # before our own subscriber, which would match too
        subs = col.subscribe(s, daemon.keys)
        daemon.status(s)
        send_sequence(s, daemon.keys, frames, "ep-json", label="widen", seq0=7)
        t.join(30)
        assert col.wait_final("ep-json") is not None
        for sub in subs:
            sub.undeclare()
    assert rc == [0]
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    beliefs = [m for m in lines if m["topic"] == "belief"]
    decisions = [m for m in lines if m["topic"] == "decision"]
    assert [b["seq"] for b in beliefs] == list(range(7, 47, 2)), daemon.log()[-3000:]   # stride 2
    assert [{k: v for k, v in b.items() if k != "topic"} for b in beliefs] == col.beliefs_of("ep-json")
    assert [d["kind"] for d in decisions] == ["early", "final"]
    assert all(d["episode"] == "ep-json" and d["label"] == "widen" for d in decisions)
    assert decisions == [{"topic": "decision", **d} for d in col.decisions]


def test_text_view_draws_bars_and_highlights_decisions(standin: StandInDaemon, capsys) -> None:
    t, rc = _run_sub(["-e", standin.endpoint, "--max-rate", "0", "--count", "2", "--color",
                      "--duration", "20"])
    wait_until(lambda: standin.belief_pub.matching_status.matching, what="the view's subscriber")
    with zenoh.open(peer_config(connect=standin.endpoint)) as cam:
        send_episode(cam, standin.keys, "ep-text", _frames([255, 0, 0, 0, 0, 0]), label="fold_fail")
        t.join(20)
    assert rc == [0]
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    belief_lines = [x for x in lines if "ep-text frame " in x]
    assert len(belief_lines) == 6
    assert "fold_ok ██████████ 1.00" in belief_lines[0]
    assert "fold_fail ██████████ 1.00" in belief_lines[-1]
    decision_lines = [x for x in lines if "decision" in x]
    assert len(decision_lines) == 2
    assert "EARLY decision" in decision_lines[0] and "FINAL decision" in decision_lines[1]
    assert all("\033[1;30;43m" in x for x in decision_lines)   # highlighted
    assert all("label fold_fail" in x for x in decision_lines)
    assert "6 beliefs, 2 decisions" in captured.err


def test_text_view_throttles_beliefs_but_never_decisions(standin: StandInDaemon, capsys) -> None:
    t, rc = _run_sub(["-e", standin.endpoint, "--max-rate", "1", "--count", "2", "--no-color",
                      "--duration", "20"])
    wait_until(lambda: standin.belief_pub.matching_status.matching, what="the view's subscriber")
    with zenoh.open(peer_config(connect=standin.endpoint)) as cam:
        send_episode(cam, standin.keys, "ep-fast", _frames([100] * 40))
        t.join(20)
    assert rc == [0]
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert len([x for x in lines if "ep-fast frame " in x]) < 5     # 40 beliefs in well under 1 s
    assert len([x for x in lines if "decision" in x]) == 2
    assert "40 beliefs, 2 decisions" in captured.err


def test_a_late_view_still_gets_the_early_decision(daemon: DaemonProc, capsys) -> None:
    col = Collector()
    with daemon.session() as s:
        subs = col.subscribe(s, daemon.keys)
        daemon.status(s)
        send_sequence(s, daemon.keys, ellipse_sequence("widen", 40, seed=501), "ep-late", label="widen")
        assert col.wait_final("ep-late") is not None
        for sub in subs:
            sub.undeclare()
    # Started after both decisions were published: they come from the decision cache.
    assert main(["sub", "-e", daemon.endpoint, "--prefix", daemon.prefix, "--decisions-only",
                 "--json", "--count", "2", "--duration", "10"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [(m["episode"], m["kind"]) for m in lines] == [("ep-late", "early"), ("ep-late", "final")]


def test_undecodable_messages_are_skipped_with_a_note(daemon: DaemonProc, capsys) -> None:
    t, rc = _run_sub(["-e", daemon.endpoint, "--prefix", daemon.prefix, "--json", "--count", "1",
                      "--duration", "30"])
    with daemon.session() as s:
        _sub_is_listening(s, daemon)
        bad = s.declare_publisher(daemon.keys.belief)     # a foreign publisher on the belief key
        bad.put(b"\xc1 not msgpack")
        bad.put(b"\x81\xa1v\x07")  # {"v": 7}: a version this build does not speak
        send_sequence(s, daemon.keys, ellipse_sequence("widen", 40, seed=501), "ep-bad")
        t.join(30)
        bad.undeclare()
    assert rc == [0]
    captured = capsys.readouterr()
    assert "undecodable payload" in captured.err and "v=7" in captured.err
    shown = [json.loads(x) for x in captured.out.splitlines()]
    assert [m["seq"] for m in shown if m["topic"] == "belief"][:3] == [0, 2, 4]
    assert "early" in [m["kind"] for m in shown if m["topic"] == "decision"]


def test_a_belief_with_a_bytes_key_is_skipped_not_fatal(daemon: DaemonProc, capsys) -> None:
    # msgpack maps may have bytes keys; json.dumps cannot write them (it ended `sub --json`).
    t, rc = _run_sub(["-e", daemon.endpoint, "--prefix", daemon.prefix, "--json", "--count", "1",
                      "--duration", "30"])
    good = {"v": 1, "cam": "cam0", "episode": "x", "frame": 0, "seq": 0, "t_capture_ns": 1,
            "t_publish_ns": 2, "missing": False, "map_state": 0, "state_posterior": [1.0],
            "actions": ["a", "b"], "log_likelihood": [-1.0, -2.0], "posterior": [0.5, 0.5]}
    with daemon.session() as s:
        _sub_is_listening(s, daemon)
        bad = s.declare_publisher(daemon.keys.belief)     # a foreign publisher on the belief key
        bad.put(wire.pack({**good, "decision": {b"action": "a"}}))
        bad.put(wire.pack({**good, "decision": None, b"extra": 1}))
        send_sequence(s, daemon.keys, ellipse_sequence("widen", 40, seed=501), "ep-keys")
        t.join(30)
        bad.undeclare()
    assert rc == [0]
    captured = capsys.readouterr()
    assert captured.err.count("is not a string") == 2 and "Traceback" not in captured.err
    shown = [json.loads(x) for x in captured.out.splitlines()]
    assert [m["seq"] for m in shown if m["topic"] == "belief"][:3] == [0, 2, 4]


def test_the_readme_subscriber_example_ends_cleanly_on_ctrl_c(standin: StandInDaemon) -> None:
    """The README's minimal subscriber, as written (aimed at the stand-in): it prints a
    decision, and Ctrl-C ends it with exit 0, no traceback (it ended in KeyboardInterrupt)."""
    import re
    import signal
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    tail = readme[readme.index("A minimal subscriber of your own"):]
    code = re.search(r"```python\n(.*?)```", tail, re.S).group(1)
    assert code.count("tcp/127.0.0.1:7447") == 1
    code = code.replace("tcp/127.0.0.1:7447", standin.endpoint)
    proc = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: standin.decision_pub is not None and proc.poll() is None, what="the example")
        first = ""
        with zenoh.open(peer_config(connect=standin.endpoint)) as cam:
            for i in range(20):                       # until the example (still starting) sees one
                send_episode(cam, standin.keys, f"ep-readme-{i}", _frames([200] * 6), label="fold_ok")
                wait_until(lambda n=2 * (i + 1): standin.counters["decisions"] >= n, what="the decisions")
                first = proc.stdout.readline() if _readable(proc) else ""
                if first:
                    break
        assert first.startswith("ep-readme-"), proc.stderr.read() if proc.poll() is not None else first
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _readable(proc, timeout: float = 0.5) -> bool:
    import select

    return bool(select.select([proc.stdout], [], [], timeout)[0])
