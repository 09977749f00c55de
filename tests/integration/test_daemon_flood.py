"""One sender flooding the frame key must not take the camera's frames, the pipeline or
SIGTERM with it: what cannot be a frame of this camera is rejected
by its size alone, before anything is copied or decoded, and one pull from Zenoh's channel
is bounded in time and looks at the stop flag.

The flooders run in processes of their own (a sender on the other core, as an attacker's
would be), for a bounded time; they stop by themselves."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from daemon_helpers import SHAPE, Collector, ellipse_sequence, send_sequence

FLOOD_S = 20.0   # the flooder's own bound; the tests stop it earlier

# A flooder: ``kind`` "huge" sends frames of the camera's size whose attachment is a msgpack
# map of ``n`` zeros (congestion control BLOCK, as fast as they go), "tiny" sends 1x1
# frames with well-formed metadata as fast as it can. It prints "ready" once it matches the
# daemon's subscriber and exits after FLOOD_S.
FLOODER = r"""
import sys, time
import msgpack, zenoh
from flexstate_clients import wire
from flexstate_clients.zenoh_args import zenoh_config

endpoint, prefix, cam, kind, n, h, w, flood_s, rate = sys.argv[1:]
n, h, w, flood_s, rate = int(n), int(h), int(w), float(flood_s), float(rate)
keys = wire.Keys(prefix, cam)
with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
    cc = zenoh.CongestionControl.BLOCK if kind == "huge" else zenoh.CongestionControl.DROP
    pub = s.declare_publisher(keys.frames, congestion_control=cc)
    while not pub.matching_status.matching:
        time.sleep(0.01)
    if kind == "huge":
        payload, att = bytes(h * w), msgpack.packb({"x": [0] * n})
    else:
        payload = b"\0"
    print("ready", flush=True)
    t0 = time.monotonic()
    seq = 0
    while (now := time.monotonic()) < t0 + flood_s:
        if rate and seq >= (now - t0) * rate:   # an absolute schedule: rate messages a second
            time.sleep(0.0005)
            continue
        if kind == "tiny":
            att = wire.frame_meta(seq, time.time_ns(), 1, 1)
        pub.put(payload, attachment=att)
        seq += 1
"""


def _flooder(daemon, kind: str, n: int = 0, rate: float = 0) -> subprocess.Popen:
    H, W = SHAPE
    proc = subprocess.Popen(
        [sys.executable, "-c", FLOODER, daemon.endpoint, daemon.prefix, daemon.cam, kind, str(n),
         str(H), str(W), str(FLOOD_S), str(rate)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(10)


def test_huge_attachments_do_not_freeze_the_pipeline_or_delay_sigterm(daemon_factory) -> None:
    d = daemon_factory("--stride", "1")
    frames = ellipse_sequence("widen", 60, seed=41)
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        flood = _flooder(d, "huge", n=30_000_000)   # 30 MB attachments
        try:
            d.wait_status(s, lambda st: st["counters"]["bad"] > 0)   # the flood reaches the daemon
            # A 100 Hz camera beside the flood: every frame is scored while it goes on.
            send_sequence(s, d.keys, frames, "cam", label="widen", period_s=0.01)
            final = col.wait_final("cam", timeout=10)
            st = d.status(s)
            assert flood.poll() is None          # still flooding
            t0 = time.monotonic()
            d.proc.send_signal(signal.SIGTERM)
            rc = d.proc.wait(timeout=20)
            elapsed = time.monotonic() - t0
        finally:
            _stop(flood)
    assert final is not None, d.log()[-3000:]
    assert final["n_processed"] == 60 and len(col.beliefs_of("cam")) == 60
    c = st["counters"]
    # Rejected by size, never decoded (decoded, the map would have failed as "wire").
    assert c["bad_reasons"].get("attachment_size", 0) >= 1 and "wire" not in c["bad_reasons"], c
    assert c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                             + c["outside_episode"] + c["pending"])
    assert rc == 0 and elapsed < 2.0, d.log()[-3000:]


def test_a_flood_of_tiny_frames_does_not_crowd_out_the_camera(daemon_factory) -> None:
    d = daemon_factory("--stride", "1")
    frames = ellipse_sequence("heighten", 100, seed=42)
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        d.status(s)
        # 30k junk frames a second: well within what the daemon rejects without losing a
        # camera frame (docs/daemon.md, "What one flooding sender can still do").
        flood = _flooder(d, "tiny", rate=30_000)
        try:
            d.wait_status(s, lambda st: st["counters"]["bad"] > 0)   # the flood reaches the daemon
            send_sequence(s, d.keys, frames, "cam", label="heighten", period_s=0.01)
            final = col.wait_final("cam", timeout=10)
            st = d.status(s)
            assert flood.poll() is None
        finally:
            _stop(flood)
    assert final is not None, d.log()[-3000:]
    c = st["counters"]
    assert c["bad_reasons"].get("size", 0) > 1000, c      # the flood reached the daemon
    assert set(c["bad_reasons"]) == {"size"}, c
    # Every camera frame scored, none lost in the channel (the camera's numbering has no hole).
    assert final["n_processed"] == 100 and len(col.beliefs_of("cam")) == 100, c
    assert c["dropped"] == 0 and c["seq_gaps"] == 0, c
