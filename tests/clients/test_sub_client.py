"""``flexstate sub``: the live view of beliefs and decisions, text and JSON lines, against the
real daemon (tiny model): what the view shows is checked against what the daemon published,
as a subscriber of the test's own received it."""

from __future__ import annotations

import json
import re
import threading

from daemon_helpers import Collector, DaemonProc, interruptible, send_sequence, wait_until

from flexstate_clients import wire
from flexstate_service.cli import main
from synth import ellipse_sequence


def _run_sub(argv: list[str]) -> tuple[threading.Thread, list[int]]:
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(main(["sub", *argv])), daemon=True)
    t.start()
    return t, rc


def _sub_is_listening(session, daemon: DaemonProc, key: str | None = None) -> None:
    """Wait until the view's subscriber of ``key`` (beliefs) is known on the daemon's side of
    the link (no other subscriber of it in ``session`` yet: the probe would match it)."""
    probe = session.declare_publisher(key or daemon.keys.belief)
    wait_until(lambda: probe.matching_status.matching, timeout=20, what="the view's subscriber")
    probe.undeclare()
    daemon.status(session)   # and the daemon's subscribers known on ours before frames go


_ANSI = re.compile(r"\033\[[0-9;]*m")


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


def test_text_view_draws_bars_and_highlights_decisions(daemon: DaemonProc, capsys) -> None:
    t, rc = _run_sub(["-e", daemon.endpoint, "--prefix", daemon.prefix, "--max-rate", "0", "--count", "2",
                      "--color", "--duration", "30"])
    col = Collector()
    with daemon.session() as s:
        _sub_is_listening(s, daemon)
        subs = col.subscribe(s, daemon.keys)
        daemon.status(s)
        send_sequence(s, daemon.keys, ellipse_sequence("heighten", 24, seed=502), "ep-text", label="widen",
                      seq0=100)
        t.join(30)
        assert col.wait_final("ep-text") is not None
        for sub in subs:
            sub.undeclare()
    assert rc == [0]
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    beliefs = col.beliefs_of("ep-text")
    belief_lines = [x for x in lines if "ep-text seq " in x]
    assert len(belief_lines) == len(beliefs) == 12          # 24 frames at stride 2
    # Each line: every action's posterior as a 10-cell bar of eighths and as a number.
    for line, b in zip(belief_lines, beliefs, strict=True):
        plain = _ANSI.sub("", line)
        assert f"seq {b['seq']:>6}" in plain and b["seq"] == b["frame"]
        assert "frame" not in plain        # the source's frame number is said once, as seq
        for name, p in zip(b["actions"], b["posterior"], strict=True):
            drawn, shown = re.search(rf"{name} (\S+) (\d\.\d\d)", plain).groups()
            assert len(drawn) == 10 and drawn.count("█") == round(p * 80) // 8, (line, p)
            assert shown == f"{p:4.2f}"
        best = b["actions"][max(range(len(b["posterior"])), key=b["posterior"].__getitem__)]
        assert re.search(rf"\033\[1m{best} ", line)            # the most probable in bold
    assert "heighten ██████████ 1.00" in belief_lines[-1]     # the episode ends sure of it
    decision_lines = [x for x in lines if "decision" in x]
    assert len(decision_lines) == 2
    assert "EARLY decision" in decision_lines[0] and "FINAL decision" in decision_lines[1]
    assert all("\033[1;30;43m" in x for x in decision_lines)   # highlighted
    assert all("label widen" in x and "wrong" in x for x in decision_lines)
    # A decision says its frame within the episode and the seq it was made at, each as such.
    decisions = [d for d in col.decisions if d["episode"] == "ep-text"]
    for line, d in zip(decision_lines, sorted(decisions, key=lambda d: d["kind"] != "early"), strict=True):
        assert d["first_frame"] == 100 and d["frame"] >= 100
        assert f" at frame {d['frame'] - 100} of the episode, seq {d['frame']} (after" in _ANSI.sub("", line)
    assert f"{len(beliefs)} beliefs, 2 decisions" in captured.err


def test_text_view_throttles_beliefs_but_never_decisions(daemon: DaemonProc, capsys) -> None:
    t, rc = _run_sub(["-e", daemon.endpoint, "--prefix", daemon.prefix, "--max-rate", "1", "--count", "2",
                      "--no-color", "--duration", "30"])
    with daemon.session() as s:
        _sub_is_listening(s, daemon)
        send_sequence(s, daemon.keys, ellipse_sequence("widen", 80, seed=503), "ep-fast")
        t.join(30)
        published = daemon.status(s)["counters"]["published"]
    assert rc == [0]
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert published == 40
    assert len([x for x in lines if "ep-fast seq " in x]) < 5     # 40 beliefs in well under 1 s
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


def test_the_readme_subscriber_example_ends_cleanly_on_ctrl_c(daemon: DaemonProc) -> None:
    """The README's minimal subscriber, as written (aimed at the daemon): it prints a
    decision, and Ctrl-C ends it with exit 0, no traceback (it ended in KeyboardInterrupt)."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    tail = readme[readme.index("A minimal subscriber of your own"):]
    code = re.search(r"```python\n(.*?)```", tail, re.S).group(1)
    assert code.count("tcp/127.0.0.1:7447") == 1 and code.count('"flexstate", "cam0"') == 1
    code = code.replace("tcp/127.0.0.1:7447", daemon.endpoint).replace('"flexstate", "cam0"',
                                                                        f'"{daemon.prefix}", "cam0"')
    proc = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=interruptible)
    try:
        with daemon.session() as s:
            # Its subscriber known here, so the decisions reach it: then one episode does.
            _sub_is_listening(s, daemon, daemon.keys.decision)
            send_sequence(s, daemon.keys, ellipse_sequence("widen", 24, seed=504), "ep-readme", label="widen")
            first = proc.stdout.readline() if _readable(proc, 20) else ""
        assert first.startswith("ep-readme "), proc.stderr.read() if proc.poll() is not None else first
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


def test_a_wrong_endpoint_is_said_not_a_silent_zero_beliefs(daemon: DaemonProc, capsys) -> None:
    """Before: `sub -e` where no daemon listens waited in silence and exited 0, "0 beliefs".
    Now it says no daemon is alive there (and goes on listening), and exits 3; the right
    endpoint, with nothing published, is not warned about."""
    from daemon_helpers import free_endpoint

    nowhere = free_endpoint()
    rc = main(["sub", "-e", nowhere, "--prefix", daemon.prefix, "--duration", "1.5", "--connect-timeout", "0.5"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert f"no daemon alive on {daemon.prefix}/cam0/alive after 0.5 s (looked at {nowhere})" in err
    assert "is `flexstate serve` running there" in err and f"no daemon was alive at {nowhere}" in err

    rc = main(["sub", "-e", daemon.endpoint, "--prefix", daemon.prefix, "--duration", "1.5",
               "--connect-timeout", "0.5"])
    err = capsys.readouterr().err
    assert rc == 0 and "no daemon" not in err, err
