"""``flexstate view`` in a real browser: headless Chromium (the system's, driven by Playwright)
loads the page while the real daemon serves a replay, both subprocesses on a loopback Zenoh
endpoint. The page must show the camera, the action names and probabilities, draw the frame
with the flex method's mask over it and the plot, move while frames come, say whether each
decision was right (from the replay's labels, then from a told outcome), and live through the
daemon going away and coming back on the same endpoint (with the paper method: no mask).

Every wait is on a condition in the page, with generous time-outs (a loaded 2-core CI
machine); the only fixed pause is the one second between the two screenshots the test
compares.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import zenoh
from daemon_helpers import ACTIONS, client_conf, ellipse_sequence, free_port, start_daemon
from synthetic import train_tiny_flex_model

from flexstate_clients import wire
from synth import write_video

CHROMIUM = "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the dev extra")
if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
    pytest.skip("no Chromium at /usr/bin/chromium (apt-get install chromium; .ci/run does)",
                allow_module_level=True)

WAIT_MS = 60_000   # per condition: the machine may be busy, nothing here measures speed
N_FRAMES = 60


def _cli(*args: str, log: Path) -> subprocess.Popen:
    with open(log, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", *args], stdout=out,
                                stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _wait_http(url: str, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert proc.poll() is None, f"view exited with {proc.returncode}:\n{log.read_text()}"
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"the view did not serve {url} in {timeout} s:\n{log.read_text()}")


@pytest.fixture(scope="module")
def tiny_flex_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("models") / "tiny-flex.flexmodel"
    train_tiny_flex_model(path)
    return path


def _state(url: str) -> dict:
    with urllib.request.urlopen(url + "api/state", timeout=5) as r:
        return json.loads(r.read())


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    for i, action in enumerate(ACTIONS * 2):
        (root / action).mkdir(parents=True, exist_ok=True)
        write_video(root / action / f"seq{i}.avi", ellipse_sequence(action, N_FRAMES, seed=700 + i))
    return root


def test_the_page_shows_a_live_replay_and_survives_a_daemon_restart(
        tmp_path: Path, tiny_model_path: Path, tiny_flex_model_path: Path, dataset: Path) -> None:
    daemon = start_daemon(tmp_path, tiny_flex_model_path, "--preview-hz", "15")
    target = ["-e", daemon.endpoint, "--prefix", daemon.prefix]
    http = f"127.0.0.1:{free_port()}"
    url = f"http://{http}/"
    view_log = tmp_path / "view.log"
    view = _cli("view", "--http", http, *target, log=view_log)
    procs = [view]

    def replay() -> subprocess.Popen:
        # About 0.4 s a pass at 600 Hz; far more passes than the test needs (stopped at the end).
        p = _cli("replay", str(dataset), *target, "--cam", daemon.cam, "--rate", "600", "--loop", "500",
                 "--quiet", "--connect-timeout", "30", log=tmp_path / f"replay-{len(procs)}.log")
        procs.append(p)
        return p

    try:
        _wait_http(url, view, view_log)
        replay_proc = replay()
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.set_default_timeout(WAIT_MS)
            page.goto(url)
            card = page.locator(f"section.cam[data-cam='{daemon.cam}']")
            card.wait_for()
            page.wait_for_function(
                "cam => { const c = document.querySelector(`section.cam[data-cam='${cam}']`);"
                " return c && c.querySelector('.badge.alive').textContent === 'live'"
                " && /key points|contour points|too few edges/.test(c.querySelector('.frame-caption').textContent)"
                " && /change/.test(c.querySelector('.mask-legend').textContent)"
                " && c.querySelectorAll('.legend .item').length === 2"
                " && /^\\d\\.\\d{3}$/.test(c.querySelector('.legend .p').textContent)"
                " && c.querySelector('.counters td.n') !== null; }", arg=daemon.cam)

            # The text: camera id, action names with probabilities, counters, a decision.
            text = card.inner_text()
            assert daemon.cam in text
            assert re.match(rf"{daemon.cam} \w+ \d\.\d\d — flexstate view$", page.title()), page.title()
            legend = card.locator(".legend").inner_text()
            for action in ACTIONS:
                assert action in legend, legend
            probs = [float(x) for x in re.findall(r"\d\.\d{3}", legend)]
            assert len(probs) == 2 and abs(sum(probs) - 1.0) < 0.01, legend
            assert "received" in text and "processed" in text and "p99" in text
            page.wait_for_function(
                "cam => /early|final/.test(document.querySelector("
                "`section.cam[data-cam='${cam}'] .decisions tbody`).textContent)", arg=daemon.cam)
            decisions = card.locator(".decisions tbody").inner_text()
            assert any(a in decisions for a in ACTIONS) and ("right" in decisions or "wrong" in decisions), decisions

            # Drawn: the frame (a grey ellipse on black, key points over it, the flex
            # method's masks translucent over it: cyan where the frame changed since the
            # episode's first) and the plot (the actions' colours on the dark background).
            drawn_js = """cam => {
                const c = document.querySelector(`section.cam[data-cam='${cam}']`);
                const px = (cv) => cv.getContext('2d').getImageData(0, 0, cv.width, cv.height).data;
                const f = px(c.querySelector('.frame-canvas'));
                let lo = 255, hi = 0, pink = 0, mask = 0;
                for (let i = 0; i < f.length; i += 4) {
                  lo = Math.min(lo, f[i + 1]); hi = Math.max(hi, f[i + 1]);
                  if (f[i] > 200 && f[i + 1] < 120 && f[i + 2] > 120) pink++;
                  if (f[i + 2] > f[i] + 50 && f[i + 1] > f[i] + 30) mask++;
                }
                const p = px(c.querySelector('.plot-canvas'));
                let blue = 0, orange = 0;
                for (let i = 0; i < p.length; i += 4) {
                  if (p[i] < 120 && p[i + 2] > 200 && p[i + 3] > 200) blue++;
                  if (p[i] > 220 && p[i + 1] > 130 && p[i + 2] < 120 && p[i + 3] > 200) orange++;
                }
                return {lo, hi, pink, blue, orange, mask};
            }"""
            # The masks of a frame early in an episode may be empty or small (nothing moved yet):
            # a few tries, until a frame whose layers all show (the same checks as below).
            for _ in range(20):
                drawn = page.evaluate(drawn_js, daemon.cam)
                if drawn["mask"] > 100 and drawn["blue"] > 50 and drawn["orange"] > 50:
                    break
                page.wait_for_timeout(250)
            assert drawn["hi"] - drawn["lo"] > 50 and drawn["pink"] > 20, drawn
            assert drawn["blue"] > 50 and drawn["orange"] > 50, drawn
            assert drawn["mask"] > 100, drawn
            # The mask off: none of its colour is left.
            card.locator(".show-mask").uncheck()
            page.wait_for_function(f"() => ({drawn_js})('{daemon.cam}').mask === 0")
            card.locator(".show-mask").check()

            # Live: two pictures of the camera's panel a second apart differ.
            # (Three tries: one second of a loaded CI machine may stall every process in it.)
            body = card.locator(".cam-body")
            for _ in range(3):
                first = body.screenshot()
                page.wait_for_timeout(1000)
                second = body.screenshot()
                if first != second:
                    break
            assert first != second, "the frame and the plot did not move in one second, three times"
            page.screenshot(path=str(tmp_path / "view-live.png"), full_page=True)

            # A told outcome (<prefix>/<cam>/outcome) overrides the label the start carried:
            # the replay stopped, the last decided episode is told the other action.
            _stop(replay_proc)
            page.wait_for_timeout(500)
            last = _state(url)["cams"][daemon.cam]["decisions"][-1]
            assert last["correct"] is True, last      # the replay's label, by the daemon
            other = next(a for a in ACTIONS if a != last["action"])
            with zenoh.open(client_conf(daemon.endpoint)) as s:
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:      # until the view's subscriber is routed
                    s.put(f"{daemon.prefix}/{daemon.cam}/outcome",
                          wire.pack({"v": wire.VERSION, "episode": last["episode"], "label": other}))
                    row = _state(url)["cams"][daemon.cam]["decisions"][-1]
                    if row["label_from"] == "outcome":
                        break
                    time.sleep(0.3)
            assert row["label"] == other and row["correct"] is False, row
            page.wait_for_function(
                "cam => { const c = document.querySelector(`section.cam[data-cam='${cam}']`);"
                " const r = c.querySelector('.decisions tbody tr');"
                " return /\\(outcome\\)/.test(r.textContent) && /wrong/.test(r.textContent)"
                " && /told outcome/.test(c.querySelector('.tally').textContent); }", arg=daemon.cam)
            page.screenshot(path=str(tmp_path / "view-outcome.png"), full_page=True)

            # The daemon goes away: the page says so and keeps what it had.
            daemon.stop()
            page.wait_for_function(
                "cam => document.querySelector(`section.cam[data-cam='${cam}'] .badge.alive`)"
                ".textContent === 'offline'", arg=daemon.cam)
            assert card.locator(".legend .item").count() == 2
            seq_before = card.locator(".frame-caption").inner_text()
            started_before = card.get_attribute("data-started")
            assert started_before

            page.screenshot(path=str(tmp_path / "view-offline.png"), full_page=True)

            # ... and comes back on the same endpoint, with the paper method this time: live
            # again, new frames drawn, no mask (the paper's picture is its key points).
            again = start_daemon(tmp_path, tiny_model_path, "--preview-hz", "15", endpoint=daemon.endpoint,
                                 prefix=daemon.prefix, cam=daemon.cam)
            try:
                replay()
                page.wait_for_function(
                    "([cam, before]) => { const c = document.querySelector(`section.cam[data-cam='${cam}']`);"
                    " return c.querySelector('.badge.alive').textContent === 'live'"
                    " && c.querySelector('.frame-caption').textContent !== before; }",
                    arg=[daemon.cam, seq_before])
                # The status is the new daemon's (started later, by more than the clocks' jitter)
                # and it counts the new replay's frames.
                page.wait_for_function(
                    "([cam, before]) => { const c = document.querySelector(`section.cam[data-cam='${cam}']`);"
                    " const r = [...c.querySelectorAll('.counters tr')].find(tr => tr.cells[0].textContent === 'received');"
                    " return Number(c.dataset.started) > Number(before) + 1"
                    " && r && parseInt(r.cells[1].textContent.replace(/,/g, '')) > 0; }",
                    arg=[daemon.cam, started_before])
                assert page.locator("#conn").inner_text() == "connected"
                page.wait_for_function(
                    "cam => /none from this method/.test(document.querySelector("
                    "`section.cam[data-cam='${cam}'] .mask-legend`).textContent)", arg=daemon.cam)
                page.screenshot(path=str(tmp_path / "view-after-restart.png"), full_page=True)
            finally:
                for p in procs[1:]:
                    _stop(p)
                again.stop()
            browser.close()
    finally:
        for p in reversed(procs):
            _stop(p)
        daemon.stop()
    assert view.returncode == 0, view_log.read_text()
