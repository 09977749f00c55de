"""What a live-view preview costs (service/flexstate_service/preview.py), per stage.

    python bench/preview.py [--frames N]

256x256 frames from the cloth simulator, the shipped dynamic model (flex: the previews'
key points are the orientation config of ``preview_features``, the overlay is its episode
reader's two 64x64 masks), one thread each for OpenCV and BLAS (as in the daemon). Prints per
preview: wall median and p99,
and this thread's CPU time (``time.thread_time``: other jobs on the machine do not inflate
it); and the frame path's side: ``PreviewTap.offer`` when no preview is due, and when one is
(the frame copy and the wake-up).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _measure(fn, n: int) -> tuple[float, float, float]:
    wall = []
    c0 = time.thread_time()
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        wall.append(time.perf_counter() - t0)
    cpu = (time.thread_time() - c0) / n
    w = np.array(wall)
    return float(np.median(w)) * 1e6, float(np.percentile(w, 99)) * 1e6, cpu * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=600)
    args = p.parse_args()

    import cv2
    from threadpoolctl import threadpool_limits

    from flexstate import accel
    from flexstate.io.persist import load_model
    from flexstate.io.zoo import default_model_path
    from flexstate.methods.method import episode_overlay
    from flexstate.methods.paper.features import frame_edge_indices
    from flexstate_clients import wire
    from flexstate_service.preview import PreviewEncoder, PreviewTap, pack_mask, preview_features
    from flexstate_service.ring import FrameRing

    threadpool_limits(1)
    cv2.setNumThreads(1)
    accel.warm_up()
    model = load_model(default_model_path("dynamic"))
    frames = _frames(args.frames)
    n = len(frames)
    features = preview_features(model)
    enc = PreviewEncoder("cam0", features)
    for f in frames[:50]:
        enc.encode(f, 0, 0)
    small = [cv2.resize(f, (128, 128), interpolation=cv2.INTER_AREA) for f in frames]
    # The overlay: an episode reader with a background (the first 64 frames stepped).
    reader = model.new_episode()
    ev, _ = reader.evidence(frames[:64])
    for j in range(64):
        reader.step(ev[j], j * model.stride)
    masks = episode_overlay(reader, frames[0])
    print(f"method {model.method}: overlay {None if masks is None else {k: m.shape for k, m in masks.items()}}")
    rows = {
        "whole preview (resize + JPEG + key points + message + pack)":
            lambda i: wire.pack(enc.encode(frames[i % n], i, 0)),
        "whole preview with the overlay (the reader's masks + packing)":
            lambda i: wire.pack(enc.encode(frames[i % n], i, 0, episode_overlay(reader, frames[i % n]))),
        "  overlay: the reader's masks (resize 256 -> 64 + compares)":
            lambda i: episode_overlay(reader, frames[i % n]),
        "  overlay: pack_mask (2 x 64x64 -> 1 KiB)":
            lambda i: pack_mask(masks),
        "  resize 256 -> 128 (INTER_AREA)":
            lambda i: cv2.resize(frames[i % n], (128, 128), interpolation=cv2.INTER_AREA),
        "  JPEG q80 of 128x128":
            lambda i: cv2.imencode(".jpg", small[i % n], [cv2.IMWRITE_JPEG_QUALITY, 80]),
        "  edge list (the model's fast path)":
            lambda i: frame_edge_indices(frames[i % n], features),
    }
    print(f"backend {accel.backend()}, {n} frames 256x256")
    print(f"{'what':62s} {'median us':>10s} {'p99 us':>8s} {'cpu us':>8s}")
    for name, fn in rows.items():
        med, p99, cpu = _measure(fn, max(n, 600))
        print(f"{name:62s} {med:10.1f} {p99:8.1f} {cpu:8.1f}")
    sizes = [len(wire.pack(enc.encode(f, 0, 0))) for f in frames[::10]]
    print(f"message size: mean {np.mean(sizes):.0f} B, max {max(sizes)} B")
    sizes = [len(wire.pack(enc.encode(f, 0, 0, episode_overlay(reader, f)))) for f in frames[::10]]
    print(f"message size with the overlay: mean {np.mean(sizes):.0f} B, max {max(sizes)} B")

    ring = FrameRing(512, frames.shape[1:])
    tap = PreviewTap(ring, enc, 15.0)
    tap._publish = lambda packed: None      # as started, without the thread: offer only
    ring.try_push(frames[0], 0, 0, 0)
    tap._next_ns = time.monotonic_ns() + 10**12
    med, p99, cpu = _measure(lambda i: tap.offer(), 200_000)
    print(f"{'frame path: offer(), no preview due':62s} {med:10.2f} {p99:8.2f} {cpu:8.2f}")

    def due(i: int) -> None:
        tap._next_ns, tap._busy = 0, False
        tap.offer()
    med, p99, cpu = _measure(due, 20_000)
    print(f"{'frame path: offer(), due (64 KiB copy + wake the encoder)':62s} {med:10.2f} {p99:8.2f} {cpu:8.2f}")


def _frames(n: int) -> np.ndarray:
    """The cloth simulator's frames, as the suite's daemon rows use (bench/run.py)."""
    from run import _sim_frames  # bench/ is on sys.path when this runs as a script

    frames = _sim_frames(n)
    if frames is None:
        raise SystemExit("the cloth simulator (flexstate.sim) is not importable")
    return frames


if __name__ == "__main__":
    main()
