"""The daemon reading a video file: each pass is an episode, frame numbers count the file's
frames, and with --exit-when-done it scores everything and exits 0 on its own."""

from __future__ import annotations

import re
import signal
import time

from daemon_helpers import Collector, ellipse_sequence

from synth import write_video

N = 40


def test_file_source_loops_with_one_episode_per_pass(daemon_factory, tmp_path) -> None:
    clip = write_video(tmp_path / "widen.avi", ellipse_sequence("widen", N, seed=8), fps=200)
    # Settings from a TOML file; a flag overrides one of them (stride 5 -> 2).
    toml = tmp_path / "serve.toml"
    toml.write_text(f'source = "file:{clip}"\nloop = 0\npace = 2\nstride = 5\nlog_format = "json"\n')
    d = daemon_factory("--config", str(toml), "--stride", "2")
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        t_end = time.monotonic() + 15
        while time.monotonic() < t_end:
            finals = [x for x in col.decisions if x["kind"] == "final"]
            if len(finals) >= 3:
                break
            time.sleep(0.02)
        st = d.status(s)
    assert d.stop(signal.SIGTERM) == 0
    finals = [x for x in col.decisions if x["kind"] == "final"]
    assert len(finals) >= 3, d.log()[-2000:]
    for f in finals:
        p = int(f["episode"].split("#")[1])
        assert f["episode"] == f"widen#{p}"
        assert f["reason"] == "source_end" and f["action"] == "widen"
        assert f["first_frame"] == p * N and f["frame"] == p * N + N - 2 and f["n_processed"] == N // 2
    # A pass we watched from its start has a belief for every processed frame.
    watched = [f for f in finals if col.beliefs_of(f["episode"])
               and col.beliefs_of(f["episode"])[0]["frame"] == f["first_frame"]]
    assert watched
    for f in watched:
        assert [b["frame"] for b in col.beliefs_of(f["episode"])] == list(range(f["first_frame"], f["first_frame"] + N, 2))
    assert st["source"]["state"] == "running" and st["source"]["spec"] == f"file:{clip}"
    assert st["config"]["episodes"] == "source" and st["config"]["stride"] == 2 and st["config"]["loop"] == 0
    assert '"event": "serving"' in d.log()  # JSON log lines, as the file asked


def test_file_source_as_fast_as_possible_exits_when_done(daemon_factory, tmp_path) -> None:
    clip = write_video(tmp_path / "h.avi", ellipse_sequence("heighten", N, seed=4), fps=100)
    d = daemon_factory("--source", f"file:{clip}", "--loop", "3", "--pace", "max", "--stride", "1",
                       "--exit-when-done", wait=False)
    assert d.proc.wait(timeout=30) == 0, d.log()[-2000:]
    log = d.log()
    stopped = dict(re.findall(r"(\w+)=(\S+)", next(ln for ln in log.splitlines() if "event=stopped" in ln)))
    assert int(stopped["received"]) == 3 * N == int(stopped["processed"])
    assert int(stopped["dropped"]) == 0 and int(stopped["decimated"]) == 0
    assert int(stopped["episodes"]) == 3 and int(stopped["decisions"]) >= 3
    finals = re.findall(r"event=decision episode=(\S+) kind=final reason=(\S+) action=(\S+)", log)
    assert finals == [(f"h#{p}", "source_end", "heighten") for p in range(3)]
