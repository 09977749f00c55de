"""The live view's page in a real browser (headless Chromium, the system's, by Playwright),
fed by a ``LiveState`` in this process over real HTTP (no daemon: the test says what the
daemons said): a mask layer named ``constructor`` breaks nothing, the "connected" badge
needs a Zenoh link, an offline camera's source is not "running", the MAP-state bars are
labelled with the actions, the rejected frames' reasons show, /favicon.ico is there."""

from __future__ import annotations

import shutil
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_view_web import belief, status

from flexstate.config import FeatureConfig
from flexstate_clients import view, wire
from flexstate_clients.zenoh_args import free_port
from flexstate_service.preview import PreviewEncoder

CHROMIUM = "/usr/bin/chromium"
playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the dev extra")
if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
    pytest.skip("no Chromium at /usr/bin/chromium (apt-get install chromium; .ci/run does)",
                allow_module_level=True)

WAIT_MS = 30_000


@pytest.fixture
def page_on() -> Iterator[tuple[view.LiveState, str, Any]]:
    st = view.LiveState("fstpage")
    stopping = threading.Event()
    srv = view.make_server(st, "127.0.0.1", free_port(), stopping=stopping)
    threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    errors: list[str] = []
    try:
        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=shutil.which("chromium") or CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.set_default_timeout(WAIT_MS)
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            yield st, url, page, errors
            browser.close()
    finally:
        stopping.set()
        srv.shutdown()
        srv.server_close()


def _preview(cam: str, layers: list[str]) -> dict[str, Any]:
    frame = np.zeros((64, 64), np.uint8)
    frame[20:40, 10:50] = 200
    masks = {name: frame[::2, ::2] > 0 for name in layers}
    enc = PreviewEncoder(cam, FeatureConfig(n_keypoints=16, min_edge_points=8))
    return wire.check_preview(wire.pack(enc.encode(frame, 1, 2, masks)))


def _text(page: Any, cam: str, sel: str) -> str:
    return page.locator(f"section.cam[data-cam='{cam}'] {sel}").first.text_content()


def test_the_page_stands_a_hostile_mask_name_and_says_what_it_knows(page_on) -> None:
    st, url, page, errors = page_on
    st.on_link(True)
    flex = {"stride": 1, "method": "flex"}
    for cam in ("evil", "good"):
        st.on_alive(cam, True)
        st.on_status(status(3.0, 10, 5, cam=cam) | {"config": flex})
        st.on_belief(belief("e1", 1, 0.7, cam=cam) | {"state_posterior": [0.7, 0.3], "map_state": 0})
    st.on_preview(_preview("evil", ["constructor", "__proto__"]))
    st.on_preview(_preview("good", ["change"]))
    page.goto(url)
    # Both cameras drawn, the one with the hostile layer names too (its legend lists them).
    page.wait_for_function(
        "() => ['evil', 'good'].every(id => { const c = document.querySelector(`section.cam[data-cam='${id}']`);"
        " return c && /fold_ok/.test(c.querySelector('.map-state').textContent)"
        " && /seq 1/.test(c.querySelector('.frame-caption').textContent); })"
        " && /constructor/.test(document.querySelector(\"section.cam[data-cam='evil'] .mask-legend\").textContent)")
    # The MAP-state bars: the actions' names, not 0/1.
    assert "fold_ok (state 0 of 2)" in _text(page, "good", ".map-state")
    label = page.locator("section.cam[data-cam='good'] .states-canvas").get_attribute("aria-label")
    assert label == "states: fold_ok 0.70, fold_fail 0.30"
    assert page.locator("#conn").text_content() == "connected"

    # Rejected frames: their reason shows beside the count.
    bad = status(4.0, 20, 5, cam="good")
    bad["counters"].update(bad=768, bad_reasons={"size": 760, "seq": 8})
    st.on_status(bad | {"config": flex})
    page.wait_for_function(
        "() => /rejected: size 760, seq 8/.test(document.querySelector(\"section.cam[data-cam='good'] .counters\").textContent)")

    # The daemon goes away: offline, and its source is no longer said to be running.
    assert _text(page, "evil", ".source") == "running"
    st.on_alive("evil", False)
    page.wait_for_function(
        "() => document.querySelector(\"section.cam[data-cam='evil'] .badge.alive\").textContent === 'offline'")
    assert _text(page, "evil", ".source") == "daemon offline"

    # The view's Zenoh link goes down: the page's link alone is not "connected".
    st.endpoints = "tcp/127.0.0.1:9"
    st.on_link(False)
    page.wait_for_function("() => /no Zenoh link/.test(document.querySelector('#conn').textContent)")
    assert "tcp/127.0.0.1:9" in page.locator("#conn").text_content()
    st.on_link(True)
    page.wait_for_function("() => document.querySelector('#conn').textContent === 'connected'")
    assert not errors, errors      # no exception on the page, no 404 (the favicon) in its console

    with urllib.request.urlopen(url + "favicon.ico", timeout=5) as r:
        assert r.status == 200 and r.headers["Content-Type"] == "image/svg+xml" and b"<svg" in r.read()
