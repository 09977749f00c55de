"""Per-frame cost of flexstate's own method beside the paper's, on one core, in one run:
python bench/flex.py [--frames N]  (writes bench/results/flex.json).

Rows: the silhouette numbers of a 256x256 frame (flexstate.silhouette) beside the paper's
shape contexts -> log emissions (FlexModel.frame_log_emissions, batched by 8); one online
step of the flex read-out (FlexEpisode.step) beside the paper's ForwardFilter.step.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from flexstate.persist import load_model
from flexstate.sim import dynamic
from flexstate.zoo import default_model_path


def per_call(fn, n: int) -> float:
    fn(0)
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=2000)
    a = ap.parse_args()
    params = dynamic.DynamicParams.sample(np.random.default_rng(3), scene_seed=7)
    frames, _ = dynamic.simulate_sequence(params, np.random.default_rng(4))
    flex = load_model(default_model_path("dynamic"))
    assert flex.method == "flex"
    from flexstate.classify import fit_model
    from flexstate.config import preset

    paper = fit_model([frames[::3], frames[1::3]], ["success", "failure"], preset("dynamic"))
    import cv2

    cv2.setNumThreads(1)   # as the daemon runs it
    n, T = a.frames, len(frames)
    out = {"machine": platform.processor() or platform.machine(), "python": platform.python_version(),
           "frames": n}
    with threadpool_limits(1):
        ep = flex.new_episode()
        out["flex_silhouettes_us_per_frame"] = per_call(lambda i: ep.evidence(frames[i % T][None]), n)
        ev = ep.evidence(frames[:8])[0]
        ep = flex.new_episode()
        out["flex_step_us"] = per_call(lambda i: ep.step(ev[i % 8], i), n)
        rng = np.random.default_rng(0)
        out["paper_features_us_per_frame"] = per_call(
            lambda i: paper.frame_log_emissions(frames[(8 * i) % (T - 8):(8 * i) % (T - 8) + 8], rng), n // 8) / 8
        le, _ = paper.frame_log_emissions(frames[:8], rng)
        filt = paper.new_filter()
        out["paper_filter_step_us"] = per_call(lambda i: filt.step(le[i % 8]), n)
    out = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in out.items()}
    path = Path(__file__).resolve().parent / "results" / "flex.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
