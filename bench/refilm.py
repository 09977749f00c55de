#!/usr/bin/env python3
"""A labelled dataset "filmed in another lab": every video of ``SRC/<action>/`` warped frame by
frame into ``OUT/<action>/`` (same names), one kind of shift at a time or all together, to
measure what a scene shift does to a model (docs/scene.md, *The final answer in a novel scene*
and *The room's light*).

- ``camera``: closer (zoom 1.15-1.3), higher and to the side (6-14 % of the side each), a barrel
  lens (k1 = -0.18) and a keystone (the camera looking down more); drawn once per video;
- ``mild``: the same, smaller (zoom 1.05-1.15, 2-7 %, k1 = -0.08);
- ``light``: the room 35-65 % darker, lit from the other side (a horizontal gradient);
- ``mildlight``: 25 % darker, a softer gradient;
- ``cloth``: the bright cloth darker (grey levels above 125 compressed to a third).

Shifts combine with commas (``--shift camera,light,cloth`` is the "all" of docs/scene.md);
1 grey level of noise is added to every frame. Videos are written as MPEG-4 part 2 (``mp4v``)
at the source's frame rate, grey in three equal channels, as the dev sets are.

    python bench/refilm.py DEVSETS/dynamic-mujoco /tmp/refilmed-all --shift camera,light,cloth --actions success,failure
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

SHIFTS = ("camera", "mild", "light", "mildlight", "cloth")


def lens_maps(n: int, zoom: float, dx: float, dy: float, k1: float, tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """Output pixel -> source pixel: a barrel lens, then a closer, higher, side camera."""
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float32)
    u, v = (xs - n / 2) / (n / 2), (ys - n / 2) / (n / 2)
    r2 = u * u + v * v
    u, v = u * (1 + k1 * r2) / zoom + dx, v * (1 + k1 * r2) / zoom + dy
    u = u * (1 + tilt * v)
    return (u * n / 2 + n / 2).astype(np.float32), (v * n / 2 + n / 2).astype(np.float32)


def light(f: np.ndarray, gain: float, grad: float) -> np.ndarray:
    g = np.linspace(gain + grad / 2, gain - grad / 2, f.shape[1], dtype=np.float32)[None, :]
    return f * g


def refilm(src: Path, out: Path, shifts: set[str], rng: np.random.Generator) -> int:
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f[:, :, 0].astype(np.float32))
    cap.release()
    if not frames:
        raise SystemExit(f"refilm: {src} has no frames")
    h, w = frames[0].shape
    if h != w:
        raise SystemExit(f"refilm: {src} is {w}x{h}; square frames only")
    # The camera is drawn for every video (dx, dy, zoom), whatever the shifts: the same seed
    # gives the same noise for every choice of shifts.
    if "mild" in shifts:
        dx, dy, zoom = rng.uniform(0.02, 0.07), rng.uniform(-0.06, -0.02), rng.uniform(1.05, 1.15)
        maps = lens_maps(w, zoom, dx, dy, -0.08, 0.05)
    else:
        dx, dy, zoom = rng.uniform(0.06, 0.14), rng.uniform(-0.14, -0.06), rng.uniform(1.15, 1.3)
        maps = lens_maps(w, zoom, dx, dy, -0.18, 0.12)
    moved = bool(shifts & {"camera", "mild"})
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        if "cloth" in shifts:
            f = np.where(f > 125.0, 125.0 + (f - 125.0) * 0.35, f)
        if moved:
            f = cv2.remap(f, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if "light" in shifts:
            f = light(f, 0.65, 0.35)
        elif "mildlight" in shifts:
            f = light(f, 0.85, 0.2)
        f = np.clip(f + rng.normal(0, 1.0, f.shape), 0, 255).astype(np.uint8)
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    return len(frames)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path, help="a labelled dataset: SRC/<action>/<video>")
    ap.add_argument("out", type=Path, help="where the re-filmed copies go (must not exist)")
    ap.add_argument("--shift", default="camera,light,cloth", help=f"comma-separated, of {', '.join(SHIFTS)}")
    ap.add_argument("--seed", type=int, default=7, help="the camera's draws and the noise (default 7)")
    ap.add_argument("--actions", help="the action folders in the order their videos are drawn for "
                                      "(default: sorted; docs/scene.md's copies: success,failure)")
    a = ap.parse_args(argv)
    shifts = {s.strip() for s in a.shift.split(",") if s.strip()}
    if not shifts or shifts - set(SHIFTS):
        ap.error(f"--shift: {sorted(shifts - set(SHIFTS)) or 'none'}; choose among {', '.join(SHIFTS)}")
    if a.out.exists():
        ap.error(f"{a.out} exists: give a new folder")
    actions = a.actions.split(",") if a.actions else sorted(p.name for p in a.src.iterdir() if p.is_dir())
    videos = [p for act in actions for p in sorted((a.src / act).glob("*")) if p.suffix in (".mp4", ".avi", ".mkv")]
    if not videos:
        ap.error(f"{a.src}: no videos under <action>/ folders ({', '.join(actions)})")
    rng = np.random.default_rng(a.seed)
    for p in videos:
        (a.out / p.parent.name).mkdir(parents=True, exist_ok=True)
        refilm(p, a.out / p.parent.name / p.name, shifts, rng)
    print(f"refilm: {len(videos)} videos to {a.out} ({', '.join(sorted(shifts))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
