"""In the secured deployment the viewer reads told outcomes and episode messages (the live
view's tally counts outcomes and names sequences through the router), and may still send
none: real `flexstate keys` configs, a real `flexstate router`, mutual TLS sessions."""

from __future__ import annotations

import threading
import time

import zenoh
from router_helpers import flexstate_cli, start_router

from flexstate_clients import wire
from flexstate_clients.wire import Keys
from flexstate_clients.zenoh_args import free_port


def test_the_viewer_reads_episodes_and_outcomes_through_the_router_and_sends_none(tmp_path) -> None:
    port = free_port()
    keys_dir = tmp_path / "keys"
    made = flexstate_cli("keys", str(keys_dir), "--router", f"tls/127.0.0.1:{port}", "--host", "localhost",
                         "--prefix", "fview")
    assert made.returncode == 0, made.stderr
    router = start_router(tmp_path, "--zenoh-config", str(keys_dir / "router.json5"), port=port)
    keys = Keys("fview", "cam0")

    def conf(role: str) -> zenoh.Config:
        return zenoh.Config.from_file(str(keys_dir / f"{role}.json5"))

    got: dict[str, list[dict]] = {"viewer": [], "daemon": []}
    lock = threading.Lock()

    def keep(who: str):
        def on(sample) -> None:
            with lock:
                got[who].append(wire.unpack(sample.payload.to_bytes()))
        return on

    try:
        with zenoh.open(conf("viewer")) as viewer, zenoh.open(conf("controller")) as ctl, \
                zenoh.open(conf("daemon")) as daemon:
            subs = [viewer.declare_subscriber(k, keep("viewer")) for k in (keys.outcome, keys.episode)]
            subs += [daemon.declare_subscriber(keys.outcome, keep("daemon"))]
            time.sleep(0.5)          # the declarations reach the router and the publishers
            ctl.put(keys.episode, wire.episode_msg("end", "ep-1", time.time_ns(), None, name="seq7"))
            ctl.put(keys.outcome, wire.outcome_msg("ep-1", "widen"))
            viewer.put(keys.outcome, wire.outcome_msg("ep-2", "heighten"))     # refused by the router
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end:
                with lock:
                    if len(got["viewer"]) >= 2 and got["daemon"]:
                        break
                time.sleep(0.02)
            time.sleep(0.5)          # room for the viewer's put, were it let through
            for s in subs:
                s.undeclare()
    finally:
        assert router.stop() == 0, router.log()[-3000:]
    # (ep-2 is the viewer's own put, which its session delivers to itself, locally.)
    kinds = sorted((m.get("kind", "outcome"), m["episode"]) for m in got["viewer"] if m["episode"] != "ep-2")
    assert kinds == [("end", "ep-1"), ("outcome", "ep-1")], got
    assert next(m for m in got["viewer"] if "kind" in m).get("name") == "seq7"
    assert [m["episode"] for m in got["daemon"]] == ["ep-1"], got["daemon"]     # the viewer's never came
