"""The README's and docs' Python examples, run as written against the real daemon (only the
endpoint and the prefix are the test's own; the frame publisher, in docs/wire.md, plays the
``fold.avi`` it names, which the test writes in the folder it runs the example in; the
subscriber is the README's; the TOML file is docs/daemon.md's)."""

from __future__ import annotations

import re
import time
from pathlib import Path

from daemon_helpers import Collector, ellipse_sequence

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
WIRE = (ROOT / "docs" / "wire.md").read_text()
DAEMON = (ROOT / "docs" / "daemon.md").read_text()


def _python_block(after: str, page: str = README) -> str:
    """The first ```python block after the text ``after`` on ``page``."""
    tail = page[page.index(after):]
    return re.search(r"```python\n(.*?)```", tail, re.S).group(1)


def _aimed_at(code: str, daemon) -> str:
    for old, new in (('"flexstate", "cam0"', f'"{daemon.prefix}", "{daemon.cam}"'),
                     ("tcp/127.0.0.1:7447", daemon.endpoint)):
        assert code.count(old) == 1, old      # the example still looks the way this test expects
        code = code.replace(old, new)
    return code


def _run_publisher_example(daemon, frames, folder: Path, monkeypatch) -> None:
    """The frame-publisher example exactly as the README has it, in ``folder`` with
    ``frames`` as its ``fold.avi``."""
    from synth import write_video

    code = _aimed_at(_python_block("Frames from a program of your own", WIRE), daemon)
    write_video(folder / "fold.avi", frames, fps=1000)
    monkeypatch.chdir(folder)
    exec(compile(code, "README.md", "exec"), {"__name__": "__main__"})


def test_the_frame_publisher_example_gets_a_final_decision(daemon, tmp_path, monkeypatch) -> None:
    frames = ellipse_sequence("widen", 40, seed=21)
    col = Collector()
    with daemon.session() as s:
        col.subscribe(s, daemon.keys)
        daemon.status(s)
        _run_publisher_example(daemon, frames, tmp_path, monkeypatch)
        final = col.wait_final("fold-001", timeout=10)
        st = daemon.status(s)
    assert final is not None, daemon.log()[-2000:]
    assert final["label"] == "success" and final["reason"] == "end"
    stride = st["config"]["stride"]
    assert final["n_processed"] == len(range(0, len(frames), stride))
    assert len(col.beliefs_of("fold-001")) == final["n_processed"]
    assert st["counters"]["bad"] == 0


def test_the_example_run_again_after_a_half_run_just_works(daemon, tmp_path, monkeypatch) -> None:
    """A run cut short left fold-001 open (its frames numbered from 0, no end). The next run's
    start, stamped later, ends the stale episode and begins it anew: every frame of the new
    run is scored (refused as duplicate_start, its frames were all rejected as seq <= the
    stale episode's last)."""
    from daemon_helpers import send_sequence

    frames = ellipse_sequence("widen", 40, seed=23)
    col = Collector()
    with daemon.session() as s:
        col.subscribe(s, daemon.keys)
        daemon.status(s)
        send_sequence(s, daemon.keys, frames[:30], "fold-001", label="success", end=False)
        t_end = time.monotonic() + 10
        while len(col.beliefs_of("fold-001")) < 15 and time.monotonic() < t_end:
            time.sleep(0.01)
        _run_publisher_example(daemon, frames, tmp_path, monkeypatch)
        t_end = time.monotonic() + 10
        while len([d for d in col.decisions if d["kind"] == "final"]) < 2 and time.monotonic() < t_end:
            time.sleep(0.02)
        st = daemon.wait_status(s, lambda st: st["counters"]["pending"] == 0)
    finals = [d for d in col.decisions if d["episode"] == "fold-001" and d["kind"] == "final"]
    assert [d["reason"] for d in finals] == ["superseded", "end"], daemon.log()[-2000:]
    stride = st["config"]["stride"]
    assert finals[0]["n_processed"] == 15
    assert finals[1]["n_processed"] == len(range(0, len(frames), stride)) and finals[1]["first_frame"] == 0
    c = st["counters"]
    assert c["bad"] == 0 and c["control_rejected"] == 0 and c["episodes"] == 2, c


def test_the_subscriber_example_prints_decisions(daemon) -> None:
    import subprocess
    import sys
    import threading

    from daemon_helpers import send_sequence, wait_until

    code = _aimed_at(_python_block("A minimal subscriber of your own"), daemon)
    # The example loops over the subscriber for ever: a process of its own, stopped at the end.
    proc = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    try:
        with daemon.session() as s:
            # The example's subscriber known on this side of the link (a probe matches it) ...
            probe = s.declare_publisher(daemon.keys.decision)
            wait_until(lambda: probe.matching_status.matching or proc.poll() is not None, 30,
                       "the example's subscriber")
            probe.undeclare()
            daemon.status(s)
            for _ in range(3):
                # ... then an episode's decisions reach it (another episode if they did not).
                send_sequence(s, daemon.keys, ellipse_sequence("heighten", 30, seed=22),
                              f"sub-{time.time_ns()}", label="heighten")
                t_end = time.monotonic() + 10
                while time.monotonic() < t_end and not any(" None " not in x for x in lines) \
                        and proc.poll() is None:
                    time.sleep(0.02)
                if any(" None " not in x for x in lines) or proc.poll() is not None:
                    break
    finally:
        proc.kill()
        proc.wait(10)
    assert lines, proc.stderr.read()
    rows = [line.split() for line in lines]
    assert all(len(r) == 5 and r[0].startswith("sub-") and r[1] in ("early", "final") for r in rows), rows
    # A final decision of an episode in which no frame was scored prints None for all three.
    scored = [r for r in rows if r[2] != "None"]
    assert scored, rows
    for _, _, action, probability, frame in scored:
        assert action in ("heighten", "widen") and 0 <= float(probability) <= 1 and int(frame) >= 0


def test_the_toml_example_as_pasted_starts_the_daemon(tmp_path) -> None:
    """docs/daemon.md's TOML file as pasted, with a model of stride 3 (the shipped one) as its
    my.flexmodel: before, its `stride = 1` beside `learn = true` was refused at start. Only
    the endpoint is the test's (a flag over the file's 0.0.0.0:7447)."""
    import shutil

    from daemon_helpers import start_daemon

    from flexstate.io.zoo import default_model_path

    block = re.search(r"```toml\n(.*?)```", DAEMON, re.S).group(1)
    (tmp_path / "serve.toml").write_text(block)
    shutil.copy(default_model_path("dynamic"), tmp_path / "my.flexmodel")
    d = start_daemon(tmp_path, tmp_path / "my.flexmodel", "--config", str(tmp_path / "serve.toml"))
    try:
        with d.session() as s:
            st = d.status(s)
        assert st["config"]["learn"] is True and st["config"]["stride"] == 3
        assert st["config"]["learn_to"] == str(tmp_path / "learnt.flexmodel")
    finally:
        assert d.stop() == 0, d.log()[-2000:]
