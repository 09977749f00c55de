"""The daemon: one Zenoh session, the source, the cameras' rings and pipelines, the Zenoh I/O.

Threads, not processes. The pipeline (it runs in the main thread) also pulls the Zenoh
frames and episode messages: Zenoh's own thread queues each sample in a bounded channel
without the GIL, and the pipeline moves them into the ring and the inbox (validated,
counted) between batches, so no thread has to take the GIL from the pipeline once a frame.
Zenoh's threads run only the queryables (rare, throttled); a file or camera source has one
reader thread feeding the ring. BLAS and OpenCV run one thread each
(``single_thread_pools``). A worker process would need ``spawn`` (``fork`` after a session is
open breaks the child) and a shared-memory ring, for little gain while Zenoh and the sender
already use the second core: docs/design.md, *Threads* (the numbers: docs/performance.md).

Several cameras (``--cam cam0,cam1,...``): one ``ServedCamera`` each (keys, ring, ingest,
inbox, pipeline, sink, queryables, token, preview), one model, one session, one warm-up.
How they share the cores (docs/multicam.md has the profile and the numbers): one pipeline
thread serves every camera, in rounds (``_loop``): each camera's queued episode messages and
frames are pulled (a bounded share of CPU each), then at most one batch of each camera is
scored, the camera whose oldest waiting frame arrived first going first. No Python runs on
Zenoh's threads for frames or episode messages (both wait in channels), so nothing waits
for the GIL there, and no GIL passes between camera threads:
- not a pipeline thread per camera (the old default; ``--thread-per-camera`` keeps it
  for bench/multicam.py to measure against): every release of the GIL (a numpy or OpenCV call, a belief put, a
  sleep) became a hand-over to another camera's thread, and taking it back waited up to a
  switch interval (5 ms) per thread in line (the profile: docs/multicam.md, *Findings*).
- not worker processes: each would load the model and the libraries again (several times
  an extra camera's memory here, its ring: docs/design.md, *Threads*) and need ``spawn`` and
  a shared-memory ring per camera, to win back only the Python part of a frame's work.
- not one feature batch across cameras: a method's episode reader keeps per-episode state
  (flex: the episode's background masks), so evidence is per episode by the ``Method``
  interface.

Zenoh entities, per camera (``Keys(prefix, cam)``):
- subscriber ``frames`` (Zenoh source only), a RingChannel pulled by the pipeline -> Ingest.offer_wire
- subscriber ``episode`` (always), a RingChannel pulled by the pipeline -> ControlInbox.offer_wire
- publisher ``belief``: congestion control DROP, so a slow subscriber never stalls us
- publisher ``decision``: a zenoh.ext AdvancedPublisher, reliable, DROP at priority
  INTERACTIVE_HIGH, with a cache of the last ``decision_history`` decisions, sample-miss
  detection (sporadic heartbeat) and publisher detection: late joiners (history) and
  subscribers that fell behind (recovery) get them from the cache; it needs
  ``timestamping/enabled`` in the config, which the daemon sets
- queryables ``belief`` (latest belief), ``status``, ``decision`` (recent decisions, one
  reply each, oldest first)
- liveliness token ``alive``
"""

from __future__ import annotations

import gc
import json
import logging
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from flexstate.errors import FlexstateError
from flexstate.methods.method import Method
from flexstate_clients import wire
from flexstate_clients.wire import Keys
from flexstate_clients.zenoh_args import zenoh_reason
from flexstate_service.config import ServiceConfig
from flexstate_service.ingest import ControlInbox, Ingest, IngestCounters
from flexstate_service.learner import Learner
from flexstate_service.logs import RateLimitedLog, event
from flexstate_service.pipeline import Pipeline, PipelineConfig
from flexstate_service.preview import with_preview
from flexstate_service.ring import FrameRing
from flexstate_service.sources import CameraSource, FileSource, Source, SourceStatus
from flexstate_service.throttle import StatusThrottle

__all__ = ["ZenohSink", "ServedCamera", "Daemon", "DEFAULT_FRAME_SHAPE", "install_signal_handlers", "single_thread_pools"]

DEFAULT_FRAME_SHAPE = (256, 256)
DRAIN_S = 0.5     # on shutdown, score what is waiting for at most this long
PULL_BUDGET_S = 0.002  # one camera's pull a round moves frames for at most this much of the thread's CPU
JUNK_PULL_BUDGET_S = 0.00025  # ... and a camera whose last pull was mostly rejected (junk), this much
LIVELINESS_CHECK_S = 1.0  # at start: how long the daemons already on the network have to say they serve a camera
_rl = RateLimitedLog()


class ZenohSink:
    """Publishes beliefs and decisions; keeps the latest belief and the recent decisions for
    the queryables. Called from the pipeline thread; the queryables read from Zenoh's."""

    def __init__(self, session: Any, keys: Keys, decision_history: int) -> None:
        import zenoh
        from zenoh import ext

        self.keys = keys
        self.belief_encoding = zenoh.Encoding(wire.encoding_for(wire.SCHEMA_BELIEF))
        self.decision_encoding = zenoh.Encoding(wire.encoding_for(wire.SCHEMA_DECISION))
        # Not express: express messages are not batched, so a burst needs many more slots of
        # the transmission queue and loses beliefs to DROP (docs/design.md, *Design reasons*).
        self.belief_pub = session.declare_publisher(
            keys.belief, encoding=self.belief_encoding,
            congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE)
        # Decisions: DROP too, or one stuck subscriber (a suspended terminal) would hold up
        # the decision for everyone, the robot controller included (docs/design.md, *Design
        # reasons*). A higher priority than the beliefs keeps
        # them out of the beliefs' queue on links that keep up; a subscriber that was too
        # slow gets them back from the cache (history, or recovery on sporadic heartbeats).
        qos = dict(encoding=self.decision_encoding, congestion_control=zenoh.CongestionControl.DROP,
                   priority=zenoh.Priority.INTERACTIVE_HIGH, reliability=zenoh.Reliability.RELIABLE)
        try:
            self.decision_pub = ext.declare_advanced_publisher(
                session, keys.decision, cache=ext.CacheConfig(max_samples=decision_history),
                sample_miss_detection=ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
                publisher_detection=True, **qos)
            self.advanced = True
        except zenoh.ZError as exc:
            # Still serve late joiners through the decision queryable.
            event(logging.WARNING, "advanced_publisher_unavailable", error=str(exc))
            self.decision_pub = session.declare_publisher(keys.decision, **qos)
            self.advanced = False
        self.latest_belief: bytes | None = None
        self.recent: deque[bytes] = deque(maxlen=decision_history)  # the history window, by design
        self.publish_errors = 0
        self._zerror = zenoh.ZError

    def belief(self, msg: dict[str, Any], packed: bytes) -> None:
        self.latest_belief = packed
        try:
            self.belief_pub.put(packed)
        except self._zerror as exc:
            self.publish_errors += 1
            _rl(logging.WARNING, "publish_failed", "belief", error=str(exc), cam=self.keys.cam)

    def decision(self, msg: dict[str, Any], packed: bytes) -> None:
        self.recent.append(packed)
        try:
            self.decision_pub.put(packed)
        except self._zerror as exc:
            self.publish_errors += 1
            _rl(logging.WARNING, "publish_failed", "decision", error=str(exc), cam=self.keys.cam)

    def undeclare(self) -> None:
        for pub in (self.belief_pub, self.decision_pub):
            pub.undeclare()


class ServedCamera:
    """One camera in the daemon, built complete on an open session: its keys, ring, ingest and
    control inbox, preview tap, sink, pipeline, Zenoh subscribers, queryables and (declared
    last: the camera is up once every entity is) its liveliness token. The model, the
    warm-up and the session are the daemon's, shared. ``status`` builds this camera's status
    answer (the daemon's ``Daemon.status``)."""

    def __init__(self, session: Any, cfg: ServiceConfig, cam: str, model: Method, *,
                 frame_shape: tuple[int, int], pipeline: PipelineConfig, learner: Learner | None,
                 status: Callable[[ServedCamera], dict[str, Any]]) -> None:
        import zenoh

        self.cam = cam
        self.keys = keys = Keys(cfg.prefix, cam)
        self.ring = FrameRing(cfg.ring_capacity, frame_shape)
        self.ingest_counters = IngestCounters()
        # The live view's frames: a tap on the ingest, encoded on a thread of its own (preview.py).
        self.ingest, self.preview = with_preview(Ingest(self.ring, self.ingest_counters), model, cam, cfg.preview_hz)
        self.inbox = ControlInbox(self.ingest)
        self.ingest.cam = self.inbox.cam = cam    # their log lines name the camera
        self.source_status = SourceStatus(str(cfg.source_spec), state="running")
        self.sink = sink = ZenohSink(session, keys, cfg.decision_history)
        self.pipeline = pipe = Pipeline(model, self.ring, self.inbox, sink, pipeline, learner=learner)

        # Built at most every status_interval_ms, answered at most status_max_hz a second:
        # any reader may ask, and a flood of queries must not take the pipeline's GIL.
        self.status_throttle = throttle = StatusThrottle(
            lambda: wire.pack(status(self)), cfg.status_interval_ms / 1000.0, cfg.status_max_hz)
        status_enc = zenoh.Encoding(wire.encoding_for(wire.SCHEMA_STATUS))

        def on_status(query: Any) -> None:
            packed = throttle.answer()
            if packed is not None:
                query.reply(keys.status, packed, encoding=status_enc)

        def on_belief(query: Any) -> None:
            latest = sink.latest_belief
            if latest is not None:
                query.reply(keys.belief, latest, encoding=sink.belief_encoding)

        def on_decision(query: Any) -> None:
            for packed in list(sink.recent):
                query.reply(keys.decision, packed, encoding=sink.decision_encoding)

        self.entities: list[Any] = [
            session.declare_queryable(keys.status, on_status),
            session.declare_queryable(keys.belief, on_belief),
            session.declare_queryable(keys.decision, on_decision),
        ]
        # Episode messages, like the frames, wait in a channel for the pipeline thread
        # (``pull_episodes``): a callback would run Python on Zenoh's thread, which waits for
        # the GIL, and every sample behind it on that link waits too (docs/multicam.md).
        # The channel holds the inbox's capacity; beyond that it drops its oldest.
        self.episode_sub = session.declare_subscriber(keys.episode, zenoh.handlers.RingChannel(self.inbox.capacity))
        self._intake_open = True
        self._junk = False      # the last pull was mostly rejected samples (pull_frames)
        if learner is not None:
            # Zenoh's thread only validates and binds an outcome; the learner's thread learns.
            self.entities.append(session.declare_subscriber(
                keys.outcome, lambda s: learner.offer_wire(s.payload.to_bytes())))
        # Zenoh frames (not a file or camera source): pulled by the pipeline thread
        # (``pull_frames``), not pushed by a callback: a callback runs on a Zenoh thread that
        # must take the GIL from the pipeline for every frame, and those hand-overs cost more
        # than the frames' own Python work (docs/design.md, *Design reasons*). Zenoh's thread
        # only queues the sample.
        self.frames_sub: Any = (session.declare_subscriber(
            keys.frames, zenoh.handlers.RingChannel(max(self.ring.capacity, 64)))
            if cfg.source_spec.kind == "zenoh" else None)
        if self.preview is not None:
            self.preview.start(session, keys, reader=lambda: getattr(pipe.episode, "reader", None))
        self.token = session.liveliness().declare_token(keys.alive)

    def pull_episodes(self) -> None:
        """Move the episode messages Zenoh has queued into the inbox (validated, counted,
        stamped with their arrival there)."""
        if not self._intake_open:
            return
        sub, offer = self.episode_sub, self.inbox.offer_wire
        while (sample := sub.try_recv()) is not None:
            offer(sample.payload.to_bytes())

    def pull_frames(self, budget_s: float = PULL_BUDGET_S, stop: threading.Event | None = None,
                    clock: Callable[[], float] = time.thread_time) -> None:
        """Move the frames Zenoh has queued into the ring (validated and counted by Ingest; a
        full ring drops the newest, counted). The channel holds ``ring_capacity`` samples and
        drops its oldest beyond that; it only fills when the pipeline thread stalls for that
        long, and such frames show as holes in the sender's numbering (``seq_gaps``).

        One pull moves frames for at most ``budget_s`` of ``clock`` (a camera's share of a
        round: the thread's CPU time, so time the machine's other jobs take from it does not
        shrink it) and ends when ``stop`` is set: a sender that fills the channel as fast as
        it is emptied must not keep the pipeline (or the other cameras, or SIGTERM) waiting;
        what it sends beyond its share waits in its own channel, and that channel drops its
        oldest. A camera whose last pull was mostly rejected samples (a flood of junk on its
        key) gets ``JUNK_PULL_BUDGET_S`` a round until a pull is not. The samples
        go to Ingest as Zenoh gave them (ZBytes): it checks their sizes before anything is
        copied or decoded (``Ingest.pull_wire``)."""
        if self.frames_sub is None or not self._intake_open:
            return
        if self._junk:
            budget_s = min(budget_s, JUNK_PULL_BUDGET_S)
        counters = self.ingest_counters
        bad0 = counters.bad_total()
        n, _ = self.ingest.pull_wire(self.frames_sub, budget_s, stop, clock)
        self._junk = n >= 16 and 2 * (counters.bad_total() - bad0) > n

    def close_intake(self, budget_s: float) -> None:
        """At stop: a last bounded pull of what Zenoh queued (scored in the drain), then the
        frame and episode subscribers undeclared."""
        self.pull_episodes()
        if self.frames_sub is not None:
            self.pull_frames(budget_s=budget_s, clock=time.monotonic)
            self.frames_sub.undeclare()
        self.pull_episodes()
        self.episode_sub.undeclare()
        self._intake_open = False

    def undeclare(self) -> None:
        """The rest of its Zenoh entities (after the token)."""
        for e in self.entities:
            e.undeclare()
        self.sink.undeclare()


class Daemon:
    """``flexstate serve``: build everything from a ServiceConfig and a loaded model; ``run``
    it with a ready ``zenoh.Config``. One ``ServedCamera`` per camera id in ``cfg.cams``,
    built once the session is open. Several cameras: one pipeline thread serves them all, in
    the order their frames arrived, a bounded share each a round (``_loop``);
    ``cfg.thread_per_camera``: the old way, a pipeline thread per camera, kept only to
    measure against (bench/multicam.py, docs/multicam.md)."""

    def __init__(self, cfg: ServiceConfig, model: Method, model_path: str | Path) -> None:
        self.cfg = cfg
        self.model = model
        self.model_path = str(model_path)
        shape = cfg.frame_shape or tuple(model.meta.get("frame_shape") or DEFAULT_FRAME_SHAPE)
        self.frame_shape = (int(shape[0]), int(shape[1]))
        self.stride = cfg.stride or model.stride
        self.seed = cfg.seed if cfg.seed is not None else model.seed
        self.cameras: list[ServedCamera] = []   # built in run(), on the open session
        self.stop = threading.Event()
        self.t_start = time.monotonic()
        self.source_spec = cfg.source_spec
        self.source: Source | None = None       # file or OpenCV camera: one camera only (config)
        self.zenoh_effective: dict[str, Any] = {}   # set from the session's config in run()
        self.learner: Learner | None = None     # one camera only (config)
        self.cert_watch: Any = None             # security.CertificateWatch of the session's TLS certificates
        if cfg.learn:
            self.learner = Learner(model, learn_to=cfg.learn_to, model_path=model_path, refit_every=cfg.refit_every,
                                   learn_actions=cfg.learn_actions, keep_per_action=cfg.learn_keep,
                                   hold_episodes=cfg.learn_hold, hold_bytes=int(cfg.learn_keep_mb * (1 << 20)),
                                   outcome_wait_s=cfg.outcome_wait_s, max_waiting=cfg.learn_waiting,
                                   write_every=cfg.learn_write_every, write_s=cfg.learn_write_s,
                                   keep_versions=cfg.learn_versions, gate_tolerance=cfg.learn_gate_tolerance)

    # -- status ---------------------------------------------------------------------------
    def resolved_config(self, cam: ServedCamera) -> dict[str, Any]:
        d = self.cfg.to_dict()
        d.update(model=self.model_path, stride=self.stride, frame_shape=list(self.frame_shape),
                 seed=self.seed, episodes=self.cfg.episode_mode, **self.zenoh_effective)
        # What the model says of its own decisions (flex: cross-validated on its training data).
        model = cam.pipeline.model
        d.update(method=model.method, estimates=model.meta.get("estimates"))
        return d

    def status(self, cam: ServedCamera) -> dict[str, Any]:
        """One camera's status: its counters, episode, source and ring (no aggregate)."""
        pipe = cam.pipeline
        counters = pipe.counter_snapshot()
        ep = pipe.episode
        src = self.source.status if self.source is not None else cam.source_status
        if self.source is None:
            src.frames = cam.ingest_counters.received  # Zenoh frames: what the subscriber got
        served = pipe.model
        extra: dict[str, Any] = {"learning": {"enabled": False} if self.learner is None
                                 else self.learner.status()}
        return wire.status_msg(
            cam=cam.cam, uptime_s=time.monotonic() - self.t_start, model_id=pipe.model_id,
            actions=served.actions, config=self.resolved_config(cam), source=src.to_dict(),
            episode=None if ep is None else ep.summary(), counters=counters,
            ring={"capacity": cam.ring.capacity, "pending": cam.ring.pending()},
            publish_errors=cam.sink.publish_errors,
            processed_per_s=pipe.processed_per_s(),
            advanced_decisions=cam.sink.advanced,
            status_queries={"answered": cam.status_throttle.answered, "refused": cam.status_throttle.refused},
            certificates=None if self.cert_watch is None else self.cert_watch.summary(),
            **extra)

    # -- the run --------------------------------------------------------------------------
    def warm_up(self) -> float:
        """Run the whole per-frame path once on a synthetic frame before serving.

        The first call of each stage pays one-off costs (allocator growth, lazy imports, JIT
        compilation when numba is installed), which a 1 kHz sender would otherwise see as a
        stall on its first frames (docs/design.md, *Where a frame goes*, "Before serving").
        Returns the seconds it took.
        Once for every camera: they share the model and its compiled kernels."""
        import cv2

        from flexstate import accel

        t0 = time.perf_counter()
        accel.warm_up()   # compiles the numba kernels, when installed
        h, w = self.frame_shape
        frame = np.full((h, w), 40, np.uint8)
        cv2.ellipse(frame, (w // 2, h // 2), (max(w // 4, 2), max(h // 3, 2)), 15, 0, 360, 200, -1)
        frames = np.repeat(frame[None], max(self.cfg.batch, 1), axis=0)
        reader = self.model.new_episode(0)
        evidence, missing = reader.evidence(frames)
        for j, m in enumerate(missing):
            reader.step(None if m else evidence[j], j)
        reader.final(len(missing))
        return time.perf_counter() - t0

    def run(self, conf: Any) -> int:
        """Serve until ``stop`` is set. ``conf``: the ``zenoh.Config`` to open the session
        with (serve.py builds it from the flags and the TOML file); the daemon adds
        ``timestamping/enabled``, which its decision publishers' cache needs."""
        import zenoh

        from flexstate import accel

        cfg = self.cfg
        try:
            conf.insert_json5("timestamping/enabled", "true")
            # What the session will really use (flags, file, defaults), for status.
            self.zenoh_effective = {
                "zenoh_mode": json.loads(conf.get_json("mode")),
                "zenoh_connect": json.loads(conf.get_json("connect/endpoints")),
                "zenoh_listen": json.loads(conf.get_json("listen/endpoints")),
                "zenoh_config": cfg.zenoh_config}
            opened = zenoh.open(conf)
        except zenoh.ZError as exc:   # a port in use, an endpoint that does not parse: one line
            ep = self.zenoh_effective
            raise FlexstateError(f"cannot open the Zenoh session (listen {ep.get('zenoh_listen')}, connect "
                                 f"{ep.get('zenoh_connect')}): {zenoh_reason(exc)}") from None
        with opened as session:
            self._refuse_served_cameras(session)
            # Warmed up once the session is open: a port in use is said before any warm-up.
            single_thread_pools()
            event(logging.INFO, "warmed_up", seconds=round(self.warm_up(), 3), backend=accel.backend())
            # Everything made so far (modules, the model, tables) lives as long as the process:
            # out of the collector's way, a full collection no longer walks it (every frame in
            # flight waited one out: docs/performance.md, *Session 2: the daemon's per-frame path*).
            gc.collect()
            gc.freeze()
            self.cameras = [self._serve_camera(session, cam) for cam in cfg.cams]
            if self.learner is not None:
                self.learner.start()
            self._start_source()
            ep = self.zenoh_effective
            event(logging.INFO, "serving", cam=cfg.cam, prefix=cfg.prefix, source=str(self.source_spec),
                  **{k: ",".join(ep[f"zenoh_{k}"]) for k in ("listen", "connect") if ep.get(f"zenoh_{k}")},
                  model=self.model_path, model_id=self.model.model_id, stride=self.stride,
                  learn=cfg.learn, learn_to=cfg.learn_to,
                  frame_shape="x".join(map(str, self.frame_shape)), episodes=cfg.episode_mode,
                  advanced_decisions=all(c.sink.advanced for c in self.cameras))
            try:
                self._serve()
            finally:
                # Stop intake first, then score what is waiting, then say the final word.
                n = len(self.cameras)
                for cam in self.cameras:
                    # What Zenoh queued is scored in the drain (a last pull, bounded too).
                    cam.close_intake(budget_s=DRAIN_S / 5 / n)
                if self.source is not None:
                    self.stop.set()
                    self.source.join(timeout=0.5)
                for cam in self.cameras:
                    cam.pipeline.drain(DRAIN_S / n)
                if self.learner is not None:
                    self.learner.stop()
                for cam in self.cameras:
                    pipe = cam.pipeline
                    rate = pipe.processed_per_s()
                    # With one camera the line is as it always was; with several it names its camera.
                    event(logging.INFO, "stopped", **({"cam": cam.cam} if n > 1 else {}),
                          processed_per_s=None if rate is None else round(rate, 1),
                          **{k: v for k, v in pipe.counter_snapshot().items() if not isinstance(v, dict)})
                    if cam.preview is not None:
                        cam.preview.stop()
                for cam in self.cameras:
                    cam.token.undeclare()
                for cam in self.cameras:
                    cam.undeclare()
        return 0

    def _refuse_served_cameras(self, session: Any) -> None:
        """Refuse to serve a camera another daemon serves (its ``alive`` token is up): two
        daemons on one camera doubled its beliefs and mixed two models' decisions."""
        alive = Keys.any_cam(self.cfg.prefix, "alive")
        ours = {Keys(self.cfg.prefix, cam).alive: cam for cam in self.cfg.cams}
        taken = sorted({ours[str(r.ok.key_expr)] for r in session.liveliness().get(alive, timeout=LIVELINESS_CHECK_S)
                        if r.ok is not None and str(r.ok.key_expr) in ours})
        if taken:
            names = ", ".join(f"{self.cfg.prefix}/{c}" for c in taken)
            raise FlexstateError(f"{names}: another daemon already serves {'it' if len(taken) == 1 else 'them'} "
                                 "(its liveliness token is up); stop it, or serve another --cam or --prefix "
                                 "(a daemon whose host or network went away keeps its token until its Zenoh lease ends, 10 s by "
                                 "default; one that exited or was killed here loses it at once)")

    def _serve_camera(self, session: Any, cam: str) -> ServedCamera:
        """One camera, complete, on its own keys (its liveliness token declared last)."""
        config = PipelineConfig.for_camera(self.cfg, cam, stride=self.stride, seed=self.seed)
        return ServedCamera(session, self.cfg, cam, self.model, frame_shape=self.frame_shape, pipeline=config,
                            learner=self.learner, status=self.status)

    def _start_source(self) -> None:
        cfg, spec = self.cfg, self.source_spec
        if spec.kind == "zenoh":
            return
        (cam,) = self.cameras   # a file or an OpenCV camera is one camera (ServiceConfig checks)
        per_source = cfg.episode_mode == "source"
        kw = {"retry_initial_s": cfg.retry_initial_s, "retry_max_s": cfg.retry_max_s}
        if spec.kind == "file":
            self.source = FileSource(str(spec.target), cam.ingest, cam.inbox, self.stop, pace=cfg.pace,
                                     fps=cfg.fps, loop=cfg.loop, episode_per_pass=per_source, **kw)
        else:
            assert spec.target is not None
            self.source = CameraSource(spec.target, cam.ingest, cam.inbox, self.stop,
                                       episode_per_stream=per_source, **kw)
        self.source.start()

    def _serve(self) -> None:
        if self.cfg.busy_poll:
            sys.setswitchinterval(0.0005)   # Zenoh's callbacks wait at most ~0.5 ms for the GIL
        if not self.cfg.thread_per_camera or len(self.cameras) == 1:
            self._loop(self.cameras)
            return
        failures: list[BaseException] = []

        def serve_one(cam: ServedCamera) -> None:
            try:
                self._loop([cam])
            except BaseException as exc:
                # As with one thread: a pipeline that fails stops the daemon (after the drain).
                failures.append(exc)
                self.stop.set()

        threads = [threading.Thread(target=serve_one, args=(cam,), name=f"pipeline:{cam.cam}", daemon=True)
                   for cam in self.cameras]
        for t in threads:
            t.start()
        self.stop.wait()
        for t in threads:
            t.join()
        if failures:
            raise failures[0]

    def _loop(self, cameras: list[ServedCamera]) -> None:
        """Rounds over ``cameras`` until ``stop``. A round: each camera's episode messages and
        its Zenoh frames (for at most ``PULL_BUDGET_S`` of CPU) pulled into its inbox and
        ring; then at most one batch of each camera scored
        (``Pipeline.run_once``), the camera whose oldest waiting frame arrived first going
        first. A camera that sends too much (or junk) fills its own channel and ring, and
        costs the others one share a round at most; one thread, so no GIL hand-over
        between cameras."""
        idle = 0
        stop, busy_poll = self.stop, self.cfg.busy_poll
        steps = [(cam, cam.ring, cam.pipeline.run_once) for cam in cameras]
        never = 1 << 62
        while not stop.is_set():
            worked = False
            for cam, _ring, _run in steps:
                cam.pull_episodes()
                cam.pull_frames(stop=stop)
            if len(steps) > 1:
                # Arrival order: the oldest waiting frame first (cameras with none last).
                order = sorted(steps, key=lambda x: int(x[1].t_arrival_ns[x[1].slot(x[1].read_count)])
                               if x[1].pending() else never)
            else:
                order = steps
            for _cam, _ring, run_once in order:
                if run_once():
                    worked = True
            if worked:
                idle = 0
                continue
            src = self.source
            if (self.cfg.exit_when_done and src is not None and src.finished.is_set()
                    and cameras[0].ring.pending() == 0 and not cameras[0].inbox.events):
                event(logging.INFO, "source_finished_exiting", source=str(self.source_spec))
                return
            if busy_poll:
                # Spin without sleeping: a sleep, even sleep(0), hands the core to whoever
                # waits and it comes back cold (docs/performance.md, *Small costs behind
                # choices in the code*). The episode callback and the
                # queryables get the GIL through the switch interval (set short in _serve).
                continue
            # Poll with a short, growing sleep: no lock or condition variable on the hot
            # path, ~0.1 ms extra latency when frames resume, a few % of a core when idle.
            idle = min(idle + 1, 20)
            time.sleep(0.00005 * idle)


def single_thread_pools() -> None:
    """BLAS (the shapeme distances) and OpenCV (blur, Canny) to one thread each.

    The pipeline is one thread by design. Idle pool workers spin-wait after each call, and
    here they took the second core from Zenoh's threads and the sender, and the latency tail
    with it (docs/performance.md, *Session 2: the daemon's per-frame path* and *Small costs
    behind choices in the code*)."""
    import cv2
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    cv2.setNumThreads(1)


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop``; the loop finishes the current batch and shuts down."""

    def handler(signum: int, frame: FrameType | None) -> None:
        event(logging.INFO, "signal", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
