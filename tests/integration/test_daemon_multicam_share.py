"""Four cameras in one daemon share its pipeline thread: a camera that floods its frame key
with junk costs only its own share (the others' counts stay exact, none of their frames is
lost), and SIGTERM drains every camera (what each had waiting is scored or counted, each
open episode gets its final decision). Real daemon, real Zenoh sessions; speed is measured
by bench/multicam.py, not here."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import zenoh
from daemon_helpers import Collector, ellipse_sequence

from flexstate_clients import wire
from flexstate_clients.wire import Keys

CAMS = ("cam0", "cam1", "cam2", "cam3")
N_FRAMES = 30
BLOCK = dict(congestion_control=zenoh.CongestionControl.BLOCK)

# 1x1 frames with well-formed metadata on one camera's key, as fast as this process goes
# (congestion control DROP), until it is killed or FLOOD_S passes. Prints "ready" once it
# matches the daemon's subscriber.
FLOODER = r"""
import sys, time
import zenoh
from flexstate_clients import wire
from flexstate_clients.zenoh_args import zenoh_config

endpoint, prefix, cam, flood_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
    pub = s.declare_publisher(wire.Keys(prefix, cam).frames, congestion_control=zenoh.CongestionControl.DROP)
    while not pub.matching_status.matching:
        time.sleep(0.01)
    print("ready", flush=True)
    t0, seq = time.monotonic(), 0
    while time.monotonic() < t0 + flood_s:
        pub.put(b"\0", attachment=wire.frame_meta(seq, time.time_ns(), 1, 1))
        seq += 1
"""


def _status(session, keys: Keys) -> dict:
    for reply in session.get(keys.status, timeout=3):
        if reply.ok is not None:
            return wire.check_status(reply.ok.payload.to_bytes())
    raise AssertionError(f"no status from {keys.status}")


def _adds_up(c: dict) -> bool:
    return c["received"] == (c["processed"] + c["decimated"] + c["dropped"] + c["bad"]
                             + c["outside_episode"] + c["pending"])


def test_a_neighbours_flood_costs_the_other_cameras_nothing(daemon_factory) -> None:
    d = daemon_factory("--cam", ",".join(CAMS), "--stride", "1", "--preview-hz", "0")
    keys = {cam: Keys(d.prefix, cam) for cam in CAMS}
    quiet = CAMS[:3]
    cols = {cam: Collector() for cam in quiet}
    with d.session() as s:
        subs = [sub for cam in quiet for sub in cols[cam].subscribe(s, keys[cam])]
        for cam in CAMS:
            _status(s, keys[cam])
        flood = subprocess.Popen([sys.executable, "-c", FLOODER, d.endpoint, d.prefix, "cam3", "20"],
                                 stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout is not None and flood.stdout.readline().strip() == "ready"
            t_end = time.monotonic() + 10
            while _status(s, keys["cam3"])["counters"]["bad"] < 1000 and time.monotonic() < t_end:
                time.sleep(0.05)
            pubs = {cam: s.declare_publisher(keys[cam].frames, **BLOCK) for cam in quiet}
            # Three cameras at 200 Hz each, interleaved as live cameras are, two episodes each.
            sent = dict.fromkeys(quiet, 0)
            for k, action in enumerate(("widen", "heighten")):
                frames = ellipse_sequence(action, N_FRAMES, seed=700 + k)
                for cam in quiet:
                    s.put(keys[cam].episode, wire.episode_msg("start", f"{cam}-{k}", time.time_ns(), action), **BLOCK)
                for f in frames:
                    for cam in quiet:
                        pubs[cam].put(f.tobytes(), attachment=wire.frame_meta(sent[cam], time.time_ns(), *f.shape))
                        sent[cam] += 1
                    time.sleep(0.005)
                for cam in quiet:
                    s.put(keys[cam].episode, wire.episode_msg("end", f"{cam}-{k}", time.time_ns(), action), **BLOCK)
            finals = {cam: [cols[cam].wait_final(f"{cam}-{k}") for k in range(2)] for cam in quiet}
            st = {cam: _status(s, keys[cam]) for cam in CAMS}
            assert flood.poll() is None, "the flood ended before the cameras did"
        finally:
            flood.kill()
            flood.wait(10)
        for sub in subs:
            sub.undeclare()
    flooded = st["cam3"]["counters"]
    assert flooded["bad_reasons"].get("size", 0) > 1000 and set(flooded["bad_reasons"]) == {"size"}, flooded
    assert _adds_up(flooded), flooded
    for cam in quiet:
        c = st[cam]["counters"]
        # Exact: every frame sent reached the ring and was scored; nothing lost, nothing extra.
        assert c["received"] == sent[cam] == 2 * N_FRAMES, (cam, c)
        assert c["processed"] == sent[cam] and c["published"] == sent[cam], (cam, c)
        assert c["dropped"] == c["bad"] == c["outside_episode"] == c["pending"] == c["seq_gaps"] == 0, (cam, c)
        assert c["episodes"] == 2 and _adds_up(c), (cam, c)
        assert all(f is not None and f["reason"] == "end" and f["n_processed"] == N_FRAMES for f in finals[cam]), \
            (cam, finals[cam], d.log()[-2000:])
        assert len(cols[cam].beliefs) == sent[cam] and {b["cam"] for b in cols[cam].beliefs} == {cam}


def test_sigterm_drains_every_camera(daemon_factory) -> None:
    """Each camera has an open episode and a burst of frames still on its way when SIGTERM
    comes: every camera's frames are scored or counted (its ``stopped`` line adds up, nothing
    pending), each gets its final decision (reason shutdown) with a belief for every frame
    scored, and the process exits 0."""
    d = daemon_factory("--cam", ",".join(CAMS), "--preview-hz", "0", "--log-format", "json", "--log-level", "info")
    keys = {cam: Keys(d.prefix, cam) for cam in CAMS}
    cols = {cam: Collector() for cam in CAMS}
    n = 60
    with d.session() as s:
        subs = [sub for cam in CAMS for sub in cols[cam].subscribe(s, keys[cam])]
        for cam in CAMS:
            _status(s, keys[cam])
        pubs = {cam: s.declare_publisher(keys[cam].frames, **BLOCK) for cam in CAMS}
        frames = ellipse_sequence("widen", n, seed=9)
        for cam in CAMS:
            s.put(keys[cam].episode, wire.episode_msg("start", f"open-{cam}", time.time_ns(), "widen"), **BLOCK)
        time.sleep(0.1)
        for i, f in enumerate(frames):   # a burst on every camera, as fast as it goes
            for cam in CAMS:
                pubs[cam].put(f.tobytes(), attachment=wire.frame_meta(i, time.time_ns(), *f.shape))
        t0 = time.monotonic()
        d.proc.send_signal(signal.SIGTERM)
        rc = d.proc.wait(timeout=10)
        elapsed = time.monotonic() - t0
        finals = {cam: cols[cam].wait_final(f"open-{cam}", timeout=5) for cam in CAMS}
        time.sleep(0.2)
        for sub in subs:
            sub.undeclare()
    log = d.log()
    assert rc == 0 and elapsed < 3.0, log[-3000:]
    stopped = {}
    for line in log.splitlines():
        if line.startswith("{"):
            doc = json.loads(line)
            if doc.get("event") == "stopped":
                stopped[doc["cam"]] = doc
    assert set(stopped) == set(CAMS), log[-3000:]
    for cam in CAMS:
        c = stopped[cam]
        assert c["pending"] == 0 and _adds_up(c), (cam, c)
        # What reached the ring was scored, or counted as dropped at shutdown: never lost.
        assert c["received"] <= n and c["bad"] == 0 and c["outside_episode"] == 0, (cam, c)
        final = finals[cam]
        assert final is not None and final["reason"] == "shutdown" and final["cam"] == cam, (cam, log[-2000:])
        assert final["n_processed"] == c["processed"] == len(cols[cam].beliefs_of(f"open-{cam}")), (cam, c, final)
