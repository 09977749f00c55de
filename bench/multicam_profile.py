"""Where a frame waits in the daemon: perf_counter_ns-style stamps around the hot path.

Installed into a daemon process by ``bench/multicam.py --profile``, which starts the daemon
as ``python -P -m multicam_profile SERVE-ARGS`` (this file's ``__main__``: ``install``, then
``flexstate serve``; ``FLEXSTATE_PROFILE_OUT`` names the JSON):
it wraps, without changing them, ``Ingest.offer_wire`` (a frame pulled from Zenoh's channel),
``Pipeline._flush`` (a batch scored), the sink's ``belief`` put, ``ControlInbox.offer_wire``
(an episode message into the inbox), ``ServedCamera.pull_frames`` and the loop's
``time.sleep``. At exit it writes one JSON of per-camera percentiles:

- ``zenoh_ms``: the sender's capture stamp -> the frame taken out of Zenoh's channel (the
  transport, Zenoh's threads, and the time the frame sat in the channel until a pipeline
  thread pulled it: the loop's cadence, its sleeps and its wait for the GIL);
- ``ring_ms``: the frame in the ring -> its batch starts (other batches, other cameras);
- ``batch_ms`` / ``batch_per_frame_ms``: a batch's features + filters + beliefs;
- ``publish_us``: one belief put;
- ``episode_cb_ms``: an episode message's send stamp -> its callback running (Python on
  Zenoh's thread: it waits for the GIL, and so does everything behind it on that thread);
- ``sleep_over_us``: how much longer the loop's sleeps took than asked (scheduler + GIL);
- ``pull_ms``: one ``pull_frames`` call, and the frames it moved.

Costs ~2 us a frame; its numbers are for where the time goes, not for the record.
"""

from __future__ import annotations

import atexit
import json
import resource
import threading
import time
import types
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

_data: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
_lock = threading.Lock()


def _add(cam: str, key: str, value: float) -> None:
    _data[cam][key].append(value)


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, float)
    if not len(a):
        return {"n": 0}
    p = np.percentile(a, [50, 90, 99, 99.9])
    return {"n": int(len(a)), "mean": round(float(a.mean()), 4), "p50": round(float(p[0]), 4),
            "p90": round(float(p[1]), 4), "p99": round(float(p[2]), 4), "p999": round(float(p[3]), 4),
            "max": round(float(a.max()), 4), "sum": round(float(a.sum()), 2)}


_timeline: list[tuple[int, int, str, str]] = []   # (start ns, end ns, what, cam): the main loop's steps


def _gaps(k: int = 25) -> list[dict[str, Any]]:
    """The ``k`` longest steps of the timeline, each with the steps around it."""
    tl = _timeline
    idx = sorted(range(len(tl)), key=lambda i: tl[i][1] - tl[i][0], reverse=True)[:k]
    out = []
    for i in sorted(idx):
        ctx = [(round((tl[j][0] - tl[i][0]) / 1e6, 3), round((tl[j][1] - tl[j][0]) / 1e6, 3), tl[j][2], tl[j][3])
               for j in range(max(0, i - 6), min(len(tl), i + 4))]
        out.append({"ms": round((tl[i][1] - tl[i][0]) / 1e6, 3), "what": tl[i][2], "cam": tl[i][3], "around": ctx})
    return out


def install(out: str) -> None:
    import os
    import sys

    from flexstate_service import daemon as dmod

    if os.environ.get("PROFILE_SWITCH_S"):
        sys.setswitchinterval(float(os.environ["PROFILE_SWITCH_S"]))
    from flexstate_service import ingest as imod
    from flexstate_service import pipeline as pmod

    # -- receive side ---------------------------------------------------------------------
    orig_offer = imod.Ingest.offer_wire

    def offer_wire(self: Any, payload: Any, attachment: Any) -> bool:
        w0 = self.ring.write_count
        ok = orig_offer(self, payload, attachment)
        if self.ring.write_count != w0:
            s = self.ring.slot(w0)
            _add(self.cam or "cam", "zenoh_ms", (time.time_ns() - int(self.ring.t_capture_ns[s])) / 1e6)
        return ok

    imod.Ingest.offer_wire = offer_wire   # type: ignore[method-assign]

    orig_inbox = imod.ControlInbox.offer_wire

    def inbox_offer(self: Any, payload: bytes) -> bool:
        t = time.time_ns()
        try:
            t_ns = msgpack.unpackb(payload).get("t_ns")
            if isinstance(t_ns, int):
                _add(self.cam or "cam", "episode_cb_ms", (t - t_ns) / 1e6)
        except Exception:  # noqa: BLE001
            pass
        t0 = time.perf_counter_ns()
        ok = orig_inbox(self, payload)
        _add(self.cam or "cam", "episode_cb_us", (time.perf_counter_ns() - t0) / 1e3)
        return ok

    imod.ControlInbox.offer_wire = inbox_offer   # type: ignore[method-assign]

    # -- pipeline -------------------------------------------------------------------------
    orig_flush = pmod.Pipeline._flush

    def flush(self: Any) -> None:
        n = self._batch_len
        if n:
            now = time.monotonic_ns()
            pos = self.episode.n_processed if self.episode is not None else -1
            for j in range(n):
                w = (now - int(self._batch_t_arrival_ns[j])) / 1e6
                _add(self.cam, "ring_ms", w)
                if w > 3:
                    _add(self.cam, "ring_over3ms_pos_in_episode", pos + j)
        t0 = time.perf_counter_ns()
        orig_flush(self)
        if n:
            dt = (time.perf_counter_ns() - t0) / 1e6
            _add(self.cam, "batch_ms", dt)
            _add(self.cam, "batch_per_frame_ms", dt / n)
            _add(self.cam, "batch_n", n)

    pmod.Pipeline._flush = flush   # type: ignore[method-assign]

    orig_run = pmod.Pipeline.run_once
    slow: list[dict[str, Any]] = []

    def run_once(self: Any) -> int:
        ev0, ep0 = len(self.inbox.events), self.counters.episodes
        t0 = time.perf_counter_ns()
        n = orig_run(self)
        t1 = time.perf_counter_ns()
        dt = (t1 - t0) / 1e6
        _timeline.append((t0, t1, "run_once", self.cam))
        _add(self.cam, "run_once_ms", dt)
        if dt > 10 and len(slow) < 200:
            slow.append({"cam": self.cam, "ms": round(dt, 2), "consumed": n, "events_before": ev0,
                         "events_after": len(self.inbox.events), "episodes_opened": self.counters.episodes - ep0,
                         "t": time.monotonic()})
        return n

    pmod.Pipeline.run_once = run_once   # type: ignore[method-assign]

    orig_close = pmod.Pipeline._close

    def close(self: Any, reason: str) -> None:
        t0 = time.perf_counter_ns()
        orig_close(self, reason)
        _add(self.cam, "close_ms", (time.perf_counter_ns() - t0) / 1e6)

    pmod.Pipeline._close = close   # type: ignore[method-assign]
    orig_open = pmod.Pipeline._open

    def open_(self: Any, *a: Any, **k: Any) -> None:
        t0 = time.perf_counter_ns()
        orig_open(self, *a, **k)
        _add(self.cam, "open_ms", (time.perf_counter_ns() - t0) / 1e6)

    pmod.Pipeline._open = open_   # type: ignore[method-assign]

    orig_belief = dmod.ZenohSink.belief

    def belief(self: Any, msg: dict[str, Any], packed: bytes) -> None:
        t0 = time.perf_counter_ns()
        orig_belief(self, msg, packed)
        _add(self.keys.cam, "publish_us", (time.perf_counter_ns() - t0) / 1e3)

    dmod.ZenohSink.belief = belief   # type: ignore[method-assign]

    orig_pull = dmod.ServedCamera.pull_frames

    def pull(cam: Any, *a: Any, **k: Any) -> None:
        w0 = cam.ingest_counters.received
        t0 = time.perf_counter_ns()
        c0 = time.thread_time_ns()
        r0 = resource.getrusage(resource.RUSAGE_THREAD)
        orig_pull(cam, *a, **k)
        n = cam.ingest_counters.received - w0
        r1 = resource.getrusage(resource.RUSAGE_THREAD)
        _timeline.append((t0, time.perf_counter_ns(),
                          f"pull n={n} cpu={(time.thread_time_ns() - c0) / 1e6:.2f}ms sys={(r1.ru_stime - r0.ru_stime) * 1e3:.2f}ms "
                          f"minflt={r1.ru_minflt - r0.ru_minflt} majflt={r1.ru_majflt - r0.ru_majflt} "
                          f"nivcsw={r1.ru_nivcsw - r0.ru_nivcsw}", cam.cam))
        if n:
            _add(cam.cam, "pull_ms", (time.perf_counter_ns() - t0) / 1e6)
            _add(cam.cam, "pull_n", n)

    dmod.ServedCamera.pull_frames = pull   # type: ignore[method-assign]

    # The loop's sleeps: daemon.py calls time.sleep through its module global ``time``.
    real_time = dmod.time
    proxy = types.SimpleNamespace(**{k: getattr(real_time, k) for k in dir(real_time) if not k.startswith("__")})

    def sleep(s: float) -> None:
        t0 = time.perf_counter_ns()
        real_time.sleep(s)
        t1 = time.perf_counter_ns()
        _timeline.append((t0, t1, f"sleep {s * 1e6:.0f}us", threading.current_thread().name))
        over = (t1 - t0) / 1e3 - s * 1e6
        _add(threading.current_thread().name, "sleep_over_us", over)
        _add(threading.current_thread().name, "sleep_asked_us", s * 1e6)

    proxy.sleep = sleep
    dmod.time = proxy   # type: ignore[assignment]

    def dump() -> None:
        res: dict[str, Any] = {cam: {k: _summary(v) for k, v in d.items()} for cam, d in sorted(_data.items())}
        res["slow_run_once"] = slow
        res["longest_steps"] = _gaps()
        Path(out).write_text(json.dumps(res, indent=1) + "\n")

    atexit.register(dump)


if __name__ == "__main__":   # python -P -m multicam_profile SERVE-ARGS (bench/multicam.py --profile)
    import os
    import sys

    install(os.environ["FLEXSTATE_PROFILE_OUT"])
    from flexstate_service.serve import main

    sys.exit(main())
