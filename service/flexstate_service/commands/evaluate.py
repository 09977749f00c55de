"""``flexstate evaluate``: the paper's repeated-split protocol over an (R, Q) grid."""

from __future__ import annotations

import argparse
from pathlib import Path

from flexstate_service.commands._common import add_model_flags, config_from_args, load_sequences

HELP = "evaluate the method on a dataset with the paper's repeated random splits (Table I, Fig. 4/7/9)"


def _grid(values: list[str]) -> list[tuple[int, int]]:
    from flexstate.errors import ConfigError

    axes: dict[str, list[int]] = {}
    for v in values:
        key, sep, nums = v.partition("=")
        if not sep or key not in ("R", "Q"):
            raise ConfigError(f"--grid {v!r}: expected R=9,11,13 or Q=3,5,7,9")
        try:
            axes[key] = [int(n) for n in nums.split(",") if n]
        except ValueError:
            raise ConfigError(f"--grid {v!r}: values must be integers") from None
    return axes.get("R", []), axes.get("Q", [])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder DATA/<action>/<sequence>")
    add_model_flags(p)
    p.add_argument("--repeats", type=int, default=100, help="random splits (default 100, as the paper)")
    p.add_argument("--train-per-class", type=int, default=6,
                   help="training sequences per action in each split (default 6)")
    p.add_argument("--grid", nargs="+", default=None, metavar="AXIS=LIST",
                   help="e.g. --grid R=9,11,13 Q=3,5,7,9 (default: the preset's R and Q)")
    p.add_argument("--out", type=Path, default=Path("evaluation"), help="output folder (default ./evaluation)")
    p.add_argument("--title", default=None, help="title of the markdown report")


def run(args: argparse.Namespace) -> int:
    from flexstate.classify import extract_features
    from flexstate.data import find_dataset
    from flexstate.errors import ConfigError, DatasetError
    from flexstate.evaluate import (
        PAPER_TABLE_I,
        evaluate,
        markdown_table,
        probe_summary,
        write_report,
    )
    from flexstate_service.commands._common import progress_bar

    cfg = config_from_args(args)
    if args.repeats < 1:
        raise ConfigError(f"--repeats {args.repeats}: must be >= 1")
    if args.train_per_class < 1:
        raise ConfigError(f"--train-per-class {args.train_per_class}: must be >= 1")
    Rs, Qs = _grid(args.grid) if args.grid else ([], [])
    grid = [(r, q) for r in (Rs or [cfg.n_states]) for q in (Qs or [cfg.n_components])]
    for r, q in grid:
        cfg.replace(n_states=r, n_components=q)   # validates each grid point up front
    ds = find_dataset(args.data)
    counts = ds.counts()
    short = {a: n for a, n in counts.items() if n <= args.train_per_class}
    if short:
        raise DatasetError(f"{args.data}: actions {short} have no sequence left for testing with "
                           f"--train-per-class {args.train_per_class}")
    frames, numbers = load_sequences([s.path for s in ds.sequences], cfg.stride)
    with progress_bar(len(frames), "shape contexts") as bar:
        feats = extract_features(frames, cfg, frame_numbers=numbers, progress=bar.update)
    del frames
    with progress_bar(args.repeats, "splits", unit="split") as bar:
        ev = evaluate(feats, ds.labels(), cfg, grid=grid, repeats=args.repeats,
                      train_per_class=args.train_per_class, seed=cfg.seed, progress=bar.update)
    paper = PAPER_TABLE_I if set(ds.actions) == {"success", "failure"} else None
    if paper:
        # Paper order: TP = success recall, TN = failure recall.
        ev.actions = ["success", "failure"]
    paths = write_report(ev, feats, ds.labels(), cfg, args.out,
                         title=args.title or f"flexstate evaluation of {args.data}", paper=paper)
    print(markdown_table(ev, paper))
    print(f"\n{probe_summary(ev)}")
    print(f"\nwrote {', '.join(str(p) for p in paths.values())}")
    return 0
