"""``flexstate simulate dynamic|static``: write a simulated dataset (videos + manifest)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

MIN_PER_CLASS = 2       # what train needs of each class (commands._common.MIN_PER_ACTION)

HELP = "simulate a dataset of cloth folds (dynamic: robot, static: T-shirt) into DIR/<action>/"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", choices=["dynamic", "static"],
                   help="dynamic: high-speed robot fold (success/failure, 1000 fps); "
                        "static: T-shirt folded by a person (good_fold/bad_fold, 30 fps)")
    count = p.add_mutually_exclusive_group(required=True)
    count.add_argument("-n", type=int, metavar="N",
                       help="number of sequences (dynamic: labels as the physics decides)")
    count.add_argument("--per-class", metavar="A=K,...",
                       help="sequences per class, e.g. success=9,failure=18 "
                            "(dynamic keeps simulating until each class has its count)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR",
                   help="output folder (new or empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0); same seed, same frames")
    p.add_argument("--frames", type=int, default=None, metavar="T",
                   help="frames per sequence (dynamic default 384 at 1000 fps; "
                        "static default 400-600 drawn per sequence)")
    p.add_argument("--max-tries", type=int, default=None, metavar="K",
                   help="with --per-class: give up after K simulated sequences (default 12 x requested)")
    p.add_argument("--preview", action="store_true", help="also write DIR/preview.png, a contact sheet")
    p.add_argument("--quiet", action="store_true", help="no progress bar (the summary is still printed)")


def run(args: argparse.Namespace) -> int:
    from flexstate.sim import SCENARIOS, parse_per_class, simulate_dataset

    per_class = None
    if args.per_class is not None:
        per_class = parse_per_class(args.per_class, SCENARIOS[args.scenario].actions)
    t0 = time.perf_counter()
    manifest = simulate_dataset(
        args.scenario, args.output, n=args.n, per_class=per_class, seed=args.seed,
        n_frames=args.frames, preview=args.preview, progress=not args.quiet,
        max_tries=args.max_tries,
    )
    seconds = time.perf_counter() - t0
    frames = sum(s["frames"] for s in manifest["sequences"])
    counts = ", ".join(f"{a} {c}" for a, c in manifest["counts"].items())
    extra = f", {manifest['discarded']} simulated and dropped" if manifest["discarded"] else ""
    print(f"wrote {len(manifest['sequences'])} sequences ({counts}{extra}) to {args.output}")
    print(f"{frames} frames in {seconds:.1f} s: {frames / seconds:.0f} frames/s (simulate + render + write)")
    if args.preview:
        print(f"preview: {Path(args.output) / 'preview.png'}")
    few = {a: c for a, c in manifest["counts"].items() if c < MIN_PER_CLASS}
    if few and per_class is None:
        # -n lets the physics label the swings (about a quarter of the dynamic ones succeed):
        # a small -n can leave a class empty, and train then refuses the data.
        n = max(MIN_PER_CLASS, max(manifest["counts"].values()) // 2)
        print(f"flexstate simulate: {counts}: train needs at least {MIN_PER_CLASS} sequences of each class "
              f"(-n leaves the labels to the simulation); ask for them with --per-class "
              f"{','.join(f'{a}={n}' for a in manifest['counts'])}", file=sys.stderr)
    return 0
