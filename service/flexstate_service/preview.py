"""The live view's frames: ``<prefix>/<cam>/preview`` at a bounded rate, off the frame path.

What the pipeline thread pays: ``PreviewIngest`` is the daemon's ``Ingest`` (the one door
into the ring) plus, after a frame is accepted, one clock read; when a preview is due (every
``1/hz`` seconds) it copies the frame it just stored into the encoder's buffer (64 KiB for
256x256, a few microseconds) and wakes the encoder thread. The encoder thread downscales
(``cv2.resize``, INTER_AREA), encodes a JPEG, takes the frame's key points with the paper's
edge detector and sampling (``flexstate.methods.paper.features``: the edge list of the model's fast path,
``key_point_indices``; its own random start,
the same for every method: the view shows what the camera gives the model) and publishes
with congestion control DROP at a low priority. OpenCV releases the GIL in all three image
steps, so they run beside the pipeline on the other core; what holds the GIL is tens of
microseconds a preview (docs/performance.md has the measured numbers).

A frame arriving while the encoder is still busy with the last one is not copied: the
preview rate bounds itself by the encoder's speed, and nothing queues.

The overlay: when the daemon gives the tap a way to the open episode's reader
(``start(..., reader=)``), the encoder thread also asks that reader for what its method sees
of the object in this frame (``flexstate.methods.method.episode_overlay``: flex's two 64x64 masks,
nothing for the paper method) and sends it bit-packed in the same message (``pack_mask``,
1 KiB). It only reads the reader's state (the pipeline may step meanwhile: a mask a frame out
of date), costs the encoder little (docs/performance.md, *The overlay (the method's mask in
the preview)*), and a failure drops the mask, never the preview.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from flexstate_clients import wire
from flexstate_service.ingest import Ingest, IngestCounters
from flexstate_service.logs import RateLimitedLog, event
from flexstate_service.ring import FrameRing

__all__ = ["PreviewEncoder", "PreviewTap", "PreviewIngest", "with_preview", "PREVIEW_SIDE", "JPEG_QUALITY",
           "pack_mask", "unpack_mask", "preview_features"]

PREVIEW_SIDE = 128     # longest side of the preview image, pixels
JPEG_QUALITY = 80
_rl = RateLimitedLog()


def pack_mask(layers: dict[str, np.ndarray]) -> dict[str, Any]:
    """Named boolean masks of one shape (h, w) -> the preview's ``mask`` field: ``{size,
    layers, bits}``, one bit a cell (``np.packbits`` of the (layers, h, w) stack). Masks over
    ``wire.MAX_MASK_SIDE`` on a side are reduced to it first (nearest cell)."""
    import cv2

    if not layers or len(layers) > wire.MAX_MASK_LAYERS:
        raise ValueError(f"{len(layers)} mask layers: need 1..{wire.MAX_MASK_LAYERS}")
    stack = np.stack([np.asarray(m, dtype=bool) for m in layers.values()])
    _, h, w = stack.shape
    if max(h, w) > wire.MAX_MASK_SIDE:
        scale = wire.MAX_MASK_SIDE / max(h, w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        stack = np.stack([cv2.resize(m.view(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
                          for m in stack])
        h, w = nh, nw
    return {"size": [int(h), int(w)], "layers": [str(n) for n in layers], "bits": np.packbits(stack).tobytes()}


def unpack_mask(mask: dict[str, Any]) -> dict[str, np.ndarray]:
    """The inverse of ``pack_mask`` (for tests and tools; the page unpacks it in JavaScript)."""
    h, w = mask["size"]
    n = len(mask["layers"])
    flat = np.unpackbits(np.frombuffer(mask["bits"], np.uint8), count=n * h * w).astype(bool)
    return dict(zip(mask["layers"], flat.reshape(n, h, w), strict=True))


class PreviewEncoder:
    """One frame -> one preview message (a dict; ``wire.pack`` it). Pure but for the rng.

    Parameters
    ----------
    cam : camera id; feature_config : the ``FeatureConfig`` whose edge detector and key-point
    count are used (the model's, so the points are the kind the model takes); side : longest
    side of the image; fmt : "jpeg" or "png"; seed : key-point sampling seed.
    """

    def __init__(self, cam: str, feature_config: Any, *, side: int = PREVIEW_SIDE,
                 fmt: str = "jpeg", quality: int = JPEG_QUALITY, seed: int = 0) -> None:
        if fmt not in wire.PREVIEW_FORMATS:
            raise ValueError(f"fmt={fmt!r}: choose one of {wire.PREVIEW_FORMATS}")
        self.cam = cam
        self.feature_config = feature_config
        self.side = int(side)
        self.fmt = fmt
        self.quality = int(quality)
        self.rng = np.random.default_rng(seed)

    def encode(self, frame: np.ndarray, seq: int, t_capture_ns: int,
               overlay: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        """``frame`` : ndarray of shape (H, W), uint8; ``overlay`` : the method's masks for
        it (``flexstate.methods.method.episode_overlay``), sent bit-packed, or None."""
        import cv2

        from flexstate.methods.paper.features import frame_edge_indices, key_point_indices

        h, w = frame.shape
        scale = min(1.0, self.side / max(h, w))
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        small = frame if scale == 1.0 else cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        if self.fmt == "jpeg":
            ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        else:
            ok, buf = cv2.imencode(".png", small, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"OpenCV could not encode a {size} {self.fmt} preview")
        # The edge list the model's fast path takes (numba, GIL released; the reference
        # edge_map costs more: docs/performance.md, *The live view's previews*), then the
        # paper's key-point sampling on it.
        cfg = self.feature_config
        flat = frame_edge_indices(frame, cfg)
        n = len(flat)
        if n < max(cfg.min_edge_points, 2):
            points: np.ndarray = np.empty((0, 2), np.int64)
            roi = None
        else:
            sel = flat[key_point_indices(n, cfg.n_keypoints, int(self.rng.integers(n)))]
            ys, xs = np.divmod(sel, w)
            points = np.stack([xs, ys], axis=1)
            roi = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
        return wire.preview_msg(cam=self.cam, seq=seq, t_capture_ns=t_capture_ns, t_publish_ns=time.time_ns(),
                                image=buf.tobytes(), fmt=self.fmt, size=size, frame_shape=(h, w),
                                points=points.tolist(), roi=roi,
                                mask=None if overlay is None else pack_mask(overlay))


class PreviewTap:
    """Takes at most ``hz`` frames a second from the producer side and publishes their
    previews from a thread of its own. ``offer`` is called by the producer right after a
    frame entered the ring; ``start(session, keys)`` / ``stop()`` bracket the publishing."""

    def __init__(self, ring: FrameRing, encoder: PreviewEncoder, hz: float) -> None:
        if not hz > 0:
            raise ValueError(f"hz={hz!r}: must be > 0 (0 = no tap at all)")
        self.ring = ring
        self.encoder = encoder
        self.period_ns = int(1e9 / hz)
        self._next_ns = 0
        self._frame = np.empty(ring.shape, ring.dtype)
        self._seq = 0
        self._t_capture_ns = 0
        self._busy = False            # the encoder owns _frame (set by the producer, cleared by the encoder)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._publish: Any = None
        self._reader: Any = None      # () -> the open episode's reader or None (the overlay)
        self.published = 0
        self.errors = 0
        self.overlay_errors = 0
        self.encode_s = 0.0           # total encoder time, for the measurements
        self.overlay_s = 0.0          # of which asking the reader for its overlay

    # -- producer side (the frame path) ---------------------------------------------------
    def offer(self) -> None:
        """The frame just stored in the ring (its newest slot) may become a preview."""
        now = time.monotonic_ns()
        if now < self._next_ns or self._busy or self._publish is None:
            return
        self._next_ns = now + self.period_ns
        ring = self.ring
        s = ring.slot(ring.write_count - 1)
        np.copyto(self._frame, ring.frames[s])
        self._seq, self._t_capture_ns = int(ring.seq[s]), int(ring.t_capture_ns[s])
        self._busy = True
        self._wake.set()

    # -- the encoder thread ---------------------------------------------------------------
    def start(self, session: Any, keys: wire.Keys, reader: Any = None) -> None:
        """Publish from now on. ``reader``: a callable returning the open episode's reader (or
        None), asked from the encoder thread for the overlay; None: previews without one."""
        import zenoh

        self._reader = reader

        pub = session.declare_publisher(
            keys.preview, encoding=zenoh.Encoding(wire.encoding_for(wire.SCHEMA_PREVIEW)),
            congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW)
        self._pub = pub
        self._publish = pub.put
        self._thread = threading.Thread(target=self._run, name="preview", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._publish = None
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._pub.undeclare()
            n = max(self.published + self.errors, 1)
            event(logging.INFO, "preview_stopped", published=self.published, errors=self.errors,
                  overlay_errors=self.overlay_errors, encode_ms_mean=round(1e3 * self.encode_s / n, 3),
                  overlay_ms_mean=round(1e3 * self.overlay_s / n, 3))

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._wake.wait(0.5):
                continue
            self._wake.clear()
            if self._stop.is_set() or not self._busy:
                continue
            self._encode_and_publish()

    def _encode_and_publish(self) -> None:
        t0 = time.perf_counter()
        overlay = self._overlay()
        self.overlay_s += time.perf_counter() - t0
        try:
            packed = wire.pack(self.encoder.encode(self._frame, self._seq, self._t_capture_ns, overlay))
        except Exception as exc:  # noqa: BLE001 - a preview must never end the daemon
            self.errors += 1
            _rl(logging.WARNING, "preview_failed", "encode", error=f"{type(exc).__name__}: {exc}")
            packed = None
        finally:
            self.encode_s += time.perf_counter() - t0
            self._busy = False
        publish = self._publish
        if packed is not None and publish is not None:
            try:
                publish(packed)
                self.published += 1
            except Exception as exc:  # noqa: BLE001 - zenoh.ZError; the frame path goes on
                self.errors += 1
                _rl(logging.WARNING, "preview_failed", "publish", error=str(exc))


    def _overlay(self) -> dict[str, np.ndarray] | None:
        """The open episode's masks for the frame being encoded; None without a reader, for a
        method without an overlay, or when asking failed (counted, logged; the preview goes)."""
        if self._reader is None:
            return None
        from flexstate.methods.method import episode_overlay

        try:
            reader = self._reader()
            return None if reader is None else episode_overlay(reader, self._frame)
        except Exception as exc:  # noqa: BLE001 - a method's overlay must never end the preview
            self.overlay_errors += 1
            _rl(logging.WARNING, "preview_failed", "overlay", error=f"{type(exc).__name__}: {exc}")
            return None


class PreviewIngest(Ingest):
    """``Ingest`` with the preview tap after every accepted frame: the hook on the frame path
    (sources and the Zenoh pull both go through the daemon's Ingest)."""

    def __init__(self, ring: FrameRing, counters: IngestCounters, tap: PreviewTap, **kw: Any) -> None:
        super().__init__(ring, counters, **kw)
        self.tap = tap

    def offer_frame(self, frame: np.ndarray, seq: int, t_capture_ns: int,
                    wait_while_full: threading.Event | None = None) -> bool:
        ok = super().offer_frame(frame, seq, t_capture_ns, wait_while_full)
        if ok:
            self.tap.offer()
        return ok

    def offer_wire(self, payload: Any, attachment: Any) -> bool:
        ok = super().offer_wire(payload, attachment)
        if ok:
            self.tap.offer()
        return ok


def preview_features(model: Any) -> Any:
    """The ``FeatureConfig`` whose key points the previews carry: the model's (paper); for a
    method without key points (flex reads masks, sent as the overlay) the paper's points,
    fewer, drawn for orientation only, on any frame with a few edges."""
    from flexstate.methods.paper.features import FeatureConfig

    features = getattr(getattr(model, "config", None), "features", None)
    return features if features is not None else FeatureConfig(n_keypoints=48, min_edge_points=16)


def with_preview(ingest: Ingest, model: Any, cam: str, hz: float, seed: int = 0
                 ) -> tuple[Ingest, PreviewTap | None]:
    """The daemon's hook: ``ingest`` as it is when ``hz`` is 0, else an Ingest on the same
    ring and counters that taps previews, and the tap (``start``/``stop`` it with the session)."""
    if not hz:
        return ingest, None
    tap = PreviewTap(ingest.ring, PreviewEncoder(cam, preview_features(model), seed=seed), hz)
    return PreviewIngest(ingest.ring, ingest.counters, tap, clock=ingest.clock), tap
