"""The README's first hour (*The first hour*), run as a newcomer runs it: its bash blocks as
written, on smaller sizes (fewer and shorter sequences), as real processes, the daemon and its
clients over a real Zenoh link on a free loopback port with multicast scouting off (the
default of every flexstate program). The lines the README says to expect are checked, in the
README's expected output and in what the commands print (key lines, not timings)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from daemon_helpers import free_port, interruptible

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
FLEXSTATE = str(Path(sys.executable).parent / "flexstate")
# The README's sizes -> the test's: 3 + 3 sequences of 60 frames, 1 + 1 kept aside, 2 + 2 trained on.
SMALLER = (("--per-class success=10,failure=10", "--per-class success=3,failure=3 --frames 60 --quiet"),
           ("| tail -2 |", "| tail -1 |"))


def _section() -> str:
    start = README.index("## The first hour")
    return README[start:README.index("\n## ", start + 1)]


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", _section(), re.S)


def _commands() -> list[str]:
    """Every command line of the section's bash blocks, comments dropped."""
    lines = [line.split("  #")[0].strip() for block in _blocks("bash") for line in block.splitlines()]
    return [line for line in lines if line]


def _smaller(command: str) -> str:
    for old, new in SMALLER:
        command = command.replace(old, new)
    return command


def _run(command: str, cwd: Path, timeout: float = 60) -> str:
    assert command.startswith(("flexstate ", "for ")), command
    proc = subprocess.run(["bash", "-c", command.replace("flexstate ", f"{FLEXSTATE} ")], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{command}\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout + proc.stderr


class _Lines:
    """A child process whose output lines are collected as they come."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     preexec_fn=interruptible)   # stopped by Ctrl-C, as a user would
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True).start()

    def wait_for(self, pattern: str, timeout: float = 30, times: int = 1) -> None:
        """Until ``times`` lines match ``pattern``."""
        t_end = time.monotonic() + timeout
        while sum(bool(re.search(pattern, x)) for x in self.lines) < times:
            assert self.proc.poll() is None and time.monotonic() < t_end, "".join(self.lines)[-3000:]
            time.sleep(0.05)

    def stop(self, timeout: float = 15) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise


def test_the_readme_says_what_to_expect_of_each_step() -> None:
    sim, train, classify, sub, replay = _blocks("text")
    assert re.search(r"^wrote 20 sequences \(success 10, failure 10", sim, re.M), sim
    assert re.search(r"^wrote my\.flexmodel \(model [0-9a-f]{12}, method flex\)", train, re.M), train
    assert "actions: failure (8), success (8)" in train and "early decisions:" in train
    rows = [line.split() for line in classify.splitlines() if line.strip()]
    assert len(rows) == 4 and all(r[0].startswith("new/") and r[1] in ("success", "failure") for r in rows), rows
    assert all(re.match(r" (EARLY|FINAL) decision cam0 ", line) for line in sub.splitlines() if line.strip()), sub
    assert "accounted        yes" in replay and "dropped          0" in replay
    assert _commands() == [
        "flexstate simulate dynamic --per-class success=10,failure=10 -o sim",
        "for a in success failure; do mkdir -p new/$a; ls sim/$a/*.avi | tail -2 | xargs mv -t new/$a; done",
        "flexstate train sim -o my.flexmodel",
        "flexstate classify my.flexmodel new",
        "flexstate serve --model my.flexmodel",
        "flexstate sub --decisions-only",
        "flexstate replay new",
    ]


def test_the_first_hour_runs_as_written(tmp_path: Path) -> None:
    simulate, hold_out, train, classify, serve, sub, replay = (_smaller(c) for c in _commands())

    # 1. simulate, and keep one of each aside
    out = _run(simulate, tmp_path)
    assert re.search(r"^wrote 6 sequences \(success 3, failure 3", out, re.M), out
    _run(hold_out, tmp_path)
    new = sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "new").glob("*/*.avi"))
    assert [p.split("/")[1] for p in new] == ["failure", "success"], new

    # 2. train on the rest
    out = _run(train, tmp_path)
    assert re.search(r"^wrote my\.flexmodel \(model [0-9a-f]{12}, method \w+\)", out, re.M), out
    assert "actions: failure (2), success (2)" in out, out

    # 3. classify the two it never saw: one line each, the answer and the early decision
    out = _run(classify, tmp_path)
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith("new/")}
    assert sorted(rows) == new, out
    for line in rows.values():
        assert line.split()[1] in ("success", "failure", "unknown") and "early:" in line, line

    # 4. serve, watch, replay: on a free loopback port (the README's default is 7447)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = _Lines([FLEXSTATE, *serve.split()[1:], "-l", endpoint], tmp_path)
    watcher = None
    try:
        daemon.wait_for(r"event=serving .*model_id=\w+ stride=\d+", 60)
        watcher = _Lines([FLEXSTATE, *sub.split()[1:], "-e", endpoint, "--no-color"], tmp_path)
        time.sleep(1.0)          # its subscriber declared (late decisions come from history anyway)
        out = _run(f"{replay} -e {endpoint}", tmp_path)
        assert re.search(r"^frames sent +120 ", out, re.M) and "accounted        yes" in out, out
        table = [line.split() for line in out.splitlines() if line.startswith(("failure/", "success/"))]
        assert sorted(r[0] for r in table) == [p[len("new/"):-len(".avi")] for p in new], out
        assert all(r[1] == r[0].split("/")[0] and r[-1] in ("yes", "no") for r in table), table
        watcher.wait_for(r"^ FINAL decision cam0 ", 15, times=2)
        finals = [x for x in watcher.lines if x.startswith(" FINAL decision cam0 ")]
        assert len(finals) == 2 and all(re.search(r": (success|failure|unknown) p=", x) for x in finals), finals

        status = json.loads(_run(f"flexstate query status -e {endpoint}", tmp_path))
        c = status["counters"]
        assert c["received"] == 120 and c["episodes"] == 2 and c["dropped"] == 0, c
        assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                                 + c["outside_episode"] + c["pending"]), c

        # 5. the live view: the page and its state, the camera and its decisions
        http = f"127.0.0.1:{free_port()}"
        view = _Lines([FLEXSTATE, "view", "--http", http, "-e", endpoint], tmp_path)
        try:
            view.wait_for(rf"flexstate view: http://{http}/", 30)
            t_end = time.monotonic() + 15
            while True:
                state = json.loads(urllib.request.urlopen(f"http://{http}/api/state", timeout=5).read())
                cam = state["cams"].get("cam0") or {}
                if cam.get("alive") and len(cam.get("decisions", [])) >= 2 or time.monotonic() > t_end:
                    break
                time.sleep(0.2)
            assert cam.get("alive") and {d["kind"] for d in cam["decisions"]} >= {"final"}, state
            assert all(d["label"] in ("success", "failure") for d in cam["decisions"]), cam["decisions"]
            page = urllib.request.urlopen(f"http://{http}/", timeout=5).read().decode()
            assert page.lstrip().lower().startswith("<!doctype html>"), page[:200]
        finally:
            assert view.stop() == 0, "".join(view.lines)[-2000:]
    finally:
        try:
            if watcher is not None:
                watcher.stop()
        finally:            # the daemon is stopped even when a client would not stop in time
            code = daemon.stop()
    assert code == 0, "".join(daemon.lines)[-3000:]
    assert any("event=stopped" in x for x in daemon.lines), "".join(daemon.lines)[-2000:]
