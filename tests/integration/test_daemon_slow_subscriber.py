"""A slow subscriber does not lower the daemon's processed rate: beliefs and decisions go
out with congestion control DROP, so the daemon keeps scoring every frame at the camera's
rate while one subscriber (of both) lags; a fast subscriber on another session still gets
every belief and every decision.

The daemon's TCP send buffer is shrunk (``--cfg transport/link/tcp/so_sndbuf``) so the slow
link congests after ~1.5k beliefs instead of ~13k: with BLOCK the daemon would then stall
for Zenoh's 5 s wait_before_close and its ring would overflow (checked by hand once by
switching the belief publisher to BLOCK: 565 frames dropped; with the decision publisher
on BLOCK: 688).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import zenoh
from daemon_helpers import Collector, ellipse_sequence

from flexstate_clients import wire

SLOW_SUB = textwrap.dedent("""
    import sys, threading, time, zenoh
    from flexstate_clients.zenoh_args import zenoh_config
    endpoint, prefix = sys.argv[1], sys.argv[2]
    n = [0]
    stop = threading.Event()
    def on_belief(sample):
        n[0] += 1
        if not stop.is_set():
            time.sleep(0.05)   # a subscriber 50x slower than the stream
    with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
        # A slow live view: beliefs and decisions through the same slow callback.
        subs = [s.declare_subscriber(prefix + "/belief", on_belief),
                s.declare_subscriber(prefix + "/decision", on_belief)]
        print("ready", flush=True)
        sys.stdin.read()       # until the test closes our stdin
        stop.set()
        print(n[0], flush=True)
        for sub in subs:
            sub.undeclare()
""")

N_FRAMES = 2400
PER_EPISODE = 400


def test_slow_subscriber_does_not_slow_the_daemon(daemon_factory, tmp_path) -> None:
    d = daemon_factory("--stride", "1", "--cfg", "transport/link/tcp/so_sndbuf:65536")
    keys = d.keys
    script = tmp_path / "slow_sub.py"
    script.write_text(SLOW_SUB)
    slow = subprocess.Popen([sys.executable, str(script), d.endpoint, f"{keys.prefix}/{keys.cam}"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert slow.stdout.readline().strip() == "ready"
        col = Collector()
        loop = ellipse_sequence("widen", 40, seed=5)
        with d.session() as s:
            col.subscribe(s, keys)
            d.status(s)
            pub = s.declare_publisher(keys.frames, congestion_control=zenoh.CongestionControl.BLOCK)
            block = {"congestion_control": zenoh.CongestionControl.BLOCK}
            t0 = time.perf_counter()
            for i in range(N_FRAMES):
                # Episodes of PER_EPISODE frames back to back, so decisions are published
                # while the slow link is congested too.
                if i % PER_EPISODE == 0:
                    if i:
                        s.put(keys.episode, wire.episode_msg("end", f"ep{i // PER_EPISODE - 1}", time.time_ns()), **block)
                    s.put(keys.episode, wire.episode_msg("start", f"ep{i // PER_EPISODE}", time.time_ns()), **block)
                # ~700 frames/s on an absolute schedule, well within the daemon's rate
                delay = t0 + i / 700 - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                f = loop[i % len(loop)]
                pub.put(f.tobytes(), attachment=wire.frame_meta(i, time.time_ns(), *f.shape))
            last = f"ep{N_FRAMES // PER_EPISODE - 1}"
            s.put(keys.episode, wire.episode_msg("end", last, time.time_ns()), **block)
            final = col.wait_final(last, timeout=15)
            st = d.wait_status(s, lambda st: st["counters"]["pending"] == 0)
        slow_got = int(slow.communicate("", timeout=20)[0].strip())
    finally:
        if slow.poll() is None:
            slow.kill()
            slow.wait()

    c = st["counters"]
    assert final is not None, d.log()[-2000:]
    assert c["dropped"] == 0 and c["bad"] == 0 and c["outside_episode"] == 0
    assert c["processed"] == c["published"] == N_FRAMES
    # The fast subscriber heard every belief and decision while the slow one lagged far behind.
    assert [b["frame"] for b in col.beliefs] == list(range(N_FRAMES))
    finals = [x for x in col.decisions if x["kind"] == "final"]
    assert [x["n_processed"] for x in finals] == [PER_EPISODE] * (N_FRAMES // PER_EPISODE)
    assert slow_got < N_FRAMES / 4
    # Capture -> publish stayed short all along (no stall waiting for the slow link).
    lat = np.array([(b["t_publish_ns"] - b["t_capture_ns"]) / 1e6 for b in col.beliefs])
    assert np.percentile(lat, 99) < 500, np.percentile(lat, [50, 99, 100])
