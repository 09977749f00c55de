"""The view's link and a certificate's expiry, through the real thing:

- the view's "connected" needs a Zenoh link: ``ViewSession`` reads it from a real
  session (no peer: not linked; a peer comes: linked; it goes: not linked again). The page
  test (tests/clients/test_view_page.py) sets ``on_link`` by hand;
- a certificate that expires while the process runs is said in an error line at
  that moment (not a day later), and the watch's summary (status) says it expired. The unit
  test (tests/service/test_keys.py) checks the watch's arithmetic on a fake clock; this runs
  its thread on the real clock."""

from __future__ import annotations

import datetime as dt
import threading
import time
from pathlib import Path

import pytest
import zenoh
from daemon_helpers import peer_config, wait_until

from flexstate_clients import view
from flexstate_clients.zenoh_args import free_port
from flexstate_service.cli import main
from flexstate_service.logs import setup_logging


def test_the_views_link_follows_its_zenoh_session() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = view.LiveState("fstlink")
    with zenoh.open(peer_config(connect=endpoint)) as sub:        # nobody listens there yet
        vs = view.ViewSession(sub, st, period_s=0.1)
        try:
            wait_until(lambda: st.zenoh_linked is False, timeout=5, what="no link said")
            assert st.snapshot()["zenoh"]["linked"] is False
            with zenoh.open(peer_config(listen=endpoint)):
                wait_until(lambda: st.zenoh_linked is True, timeout=15, what="the link once a peer listens")
            wait_until(lambda: st.zenoh_linked is False, timeout=15, what="no link once the peer has gone")
        finally:
            vs.close()


def test_a_certificate_that_expires_while_running_is_said_then(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                              ) -> None:
    from test_keys import _reissue

    from flexstate_service.security import CertificateWatch

    out = tmp_path / "k"
    assert main(["keys", str(out), "--router", "tls/127.0.0.1:7447"]) == 0
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    _reissue(out, "daemon", now - dt.timedelta(days=1), now + dt.timedelta(seconds=3))
    setup_logging("info", "kv")
    capsys.readouterr()
    watch = CertificateWatch.of(zenoh.Config.from_file(str(out / "daemon.json5")))
    watch.check()                                     # at start: expires soon, a warning
    started = capsys.readouterr().err
    assert "event=certificate_expiring" in started and "level=warning" in started and "--renew daemon" in started
    stop = threading.Event()
    t0 = time.monotonic()
    watch.start(stop)
    try:
        err = ""
        while "event=certificate_expired" not in err and time.monotonic() - t0 < 8:
            time.sleep(0.1)
            err += capsys.readouterr().err
    finally:
        stop.set()
        watch.thread.join(2)
    line = next((ln for ln in err.splitlines() if "event=certificate_expired" in ln), None)
    assert line is not None, err
    assert "level=error" in line and "expired on" in line and "--renew daemon" in line
    assert time.monotonic() - t0 < 8                  # at the moment it expired, not a day later
    role = next(s for s in watch.summary() if s["what"] == "this role's certificate")
    assert role["expired"] is True and role["days_left"] <= 0
