"""``flexstate evaluate``: the paper's repeated-split protocol over an (R, Q) grid."""

from __future__ import annotations

import argparse
from pathlib import Path

from flexstate_service.commands._common import add_model_flags, config_from_args, load_dataset

HELP = ("evaluate on a dataset with the paper's repeated random splits: --method flex (default) compares "
        "flexstate's method with the paper's on the same splits (early decisions, accuracy vs earliness); "
        "--method paper gives the paper's report (Table I, Fig. 4/7/9)")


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
    p.add_argument("--repeats", type=int, default=None,
                   help="random splits (default: 100 with --method paper, as the paper; 20 with --method flex)")
    p.add_argument("--train-per-class", type=int, default=None,
                   help="training sequences per action in each split (default: --method paper 6, as the "
                        "paper; --method flex as many as an early-decision rule needs at --target-precision, "
                        "8 at 0.9, if the data leaves a sequence of each action to test)")
    p.add_argument("--deadline", default=None, metavar="FRAME|PCT%",
                   help="--method flex: 'decided right by' this source frame, or this share of each "
                        "sequence (e.g. 75%%) (default: frame 264 for --preset dynamic, 75%% for static)")
    p.add_argument("--grid", nargs="+", default=None, metavar="AXIS=LIST",
                   help="e.g. --grid R=9,11,13 Q=3,5,7,9 (default: the preset's R and Q)")
    p.add_argument("--cut-training", action="store_true",
                   help="--method flex: cut the flex method's training sequences of each split to the "
                        "shortest (a workaround: its read-out fails on unequal lengths, e.g. the static "
                        "simulator)")
    p.add_argument("--no-backoff", action="store_true",
                   help="flex: keep the silhouette read-out on splits where it gains no evidence "
                        "(default: back off to the paper's HMM there, final decisions only, as train does)")
    p.add_argument("--no-events", action="store_true",
                   help="flex, --preset static: never read a split with the fold-event reader (default: "
                        "where its leave-one-out balanced accuracy reaches 0.7, as train does)")
    p.add_argument("--out", type=Path, default=Path("evaluation"), help="output folder (default ./evaluation)")
    p.add_argument("--title", default=None, help="title of the markdown report")


def run(args: argparse.Namespace) -> int:
    from flexstate.errors import ConfigError, DatasetError
    from flexstate.evaluation.evaluate import (
        PAPER_TABLE_I,
        evaluate,
        markdown_table,
        probe_summary,
        write_report,
    )
    from flexstate.io.data import find_dataset
    from flexstate.methods.paper.classify import extract_features
    from flexstate_service.commands._common import progress_bar

    if args.method == "flex":
        return _run_flex(args)
    cfg = config_from_args(args)
    if args.train_per_class is None:
        args.train_per_class = 6
    if args.repeats is None:
        args.repeats = 100
    if args.repeats < 1:
        raise ConfigError(f"--repeats {args.repeats}: must be >= 1")
    if args.train_per_class < 1:
        raise ConfigError(f"--train-per-class {args.train_per_class}: must be >= 1")
    Rs, Qs = _grid(args.grid) if args.grid else ([], [])
    grid = [(r, q) for r in (Rs or [cfg.n_states]) for q in (Qs or [cfg.n_components])]
    for r, q in grid:
        cfg.replace(n_states=r, n_components=q)   # validates each grid point up front
    ds, frames, numbers = load_dataset(find_dataset(args.data), cfg.stride, "evaluate")
    counts = ds.counts()
    short = {a: n for a, n in counts.items() if n <= args.train_per_class}
    if short:
        raise DatasetError(f"{args.data}: actions {short} have no sequence left for testing with "
                           f"--train-per-class {args.train_per_class}")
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


def _rule_needs(target: float, n_actions: int) -> tuple[int, int]:
    """Training episodes a flex rule needs at ``target`` (stopping.min_decisions cross-validated
    decisions, one an episode), and of each action when they are spread evenly."""
    from flexstate.methods.stopping import min_decisions

    total = min_decisions(target)
    return total, -(-total // n_actions)


def _deadline(value: str | None, preset: str) -> tuple[int | None, float | None]:
    from flexstate.errors import ConfigError

    if value is None:
        return (264, None) if preset == "dynamic" else (None, 0.75)
    try:
        if value.endswith("%"):
            frac = float(value[:-1]) / 100
            if not 0 < frac <= 1:
                raise ValueError
            return None, frac
        frame = int(value)
        if frame < 0:
            raise ValueError
        return frame, None
    except ValueError:
        raise ConfigError(f"--deadline {value!r}: a source frame (e.g. 264) or a share (e.g. 75%)") from None


def _run_flex(args: argparse.Namespace) -> int:
    """flexstate's method beside the paper's (at the preset's R, Q), on the same splits."""
    import numpy as np

    from flexstate.errors import ConfigError, DatasetError
    from flexstate.evaluation.early import compare, comparison_table, flex_numbers, write_comparison
    from flexstate.io.data import find_dataset
    from flexstate.methods.flex.scene import first_frames_features
    from flexstate.methods.paper.classify import extract_features
    from flexstate_service.commands._common import flex_config_from_args, progress_bar

    if args.grid:
        raise ConfigError("--grid: the paper method's (R, Q) grid; add --method paper")
    # The paper's flags (-M, -K, -R, -Q, ...) set the paper side of the comparison (default:
    # the preset's); the shared ones (--stride, --seed) both.
    paper_only = ("keypoints", "shapemes", "states", "components", "pseudo_count", "learned_prior")
    fcfg = flex_config_from_args(argparse.Namespace(**{**vars(args), **{f: None for f in paper_only}}))
    pcfg = config_from_args(args)
    if args.repeats is None:
        args.repeats = 20
    if args.repeats < 1:
        raise ConfigError(f"--repeats {args.repeats}: must be >= 1")
    if args.train_per_class is not None and args.train_per_class < 2:
        raise ConfigError(f"--train-per-class {args.train_per_class}: the flex method needs at least 2")
    deadline_frame, deadline_fraction = _deadline(args.deadline, args.preset)
    ds, frames, numbers = load_dataset(find_dataset(args.data), fcfg.stride, "evaluate")
    need_total, need = _rule_needs(fcfg.target_precision, len(ds.actions))
    if args.train_per_class is None:
        # Enough training episodes per split for a rule to show its precision (fewer: flex
        # decides at the end only, and "right by frame 264" reads 0.00 beside the paper's).
        args.train_per_class = max(2, min(need, min(ds.counts().values()) - 1))
    short = {a: n for a, n in ds.counts().items() if n <= args.train_per_class}
    if short:
        raise DatasetError(f"{args.data}: actions {short} have no sequence left for testing with "
                           f"--train-per-class {args.train_per_class}")
    with progress_bar(len(frames), "silhouettes") as bar:
        nums = flex_numbers(frames, fcfg, progress=bar.update)
    scenes = np.array([first_frames_features(f) for f in frames])   # as train: the scene check
    with progress_bar(len(frames), "shape contexts") as bar:
        feats = extract_features(frames, pcfg, frame_numbers=numbers, progress=bar.update)
    del frames
    events = None
    if args.preset == "static" and not args.no_events:
        from flexstate.methods.events.eventmethod import still_features_of_videos

        with progress_bar(len(ds.sequences), "still-scene readers (every frame)") as bar:
            events, _ = still_features_of_videos([s.path for s in ds.sequences], progress=bar.update)
    with progress_bar(args.repeats, "splits", unit="split") as bar:
        c = compare(ds.labels(), flex_config=fcfg, paper_config=pcfg, numbers=nums, features=feats,
                    frame_numbers=numbers, repeats=args.repeats, train_per_class=args.train_per_class,
                    seed=pcfg.seed, deadline_frame=deadline_frame, deadline_fraction=deadline_fraction,
                    cut_training=args.cut_training, backoff=not args.no_backoff, events=events, scenes=scenes,
                    progress=bar.update)
    c.meta["data"] = str(args.data)
    c.meta["preset"] = args.preset
    paths = write_comparison(c, args.out, title=args.title or f"flexstate's method beside the paper's on {args.data}")
    print(f"{args.repeats} splits, {args.train_per_class} training sequences of each action in each")
    print(comparison_table(c))
    n_train = args.train_per_class * len(ds.actions)
    if args.train_per_class < need:
        print(f"\nflex makes no early decisions here: each split trains on {n_train} episodes, and a rule needs "
              f"{need_total} ({need} of each action) to show precision {fcfg.target_precision:.2f} "
              f"out of fold; its early rows are of the final decision only (--train-per-class {need} or more, "
              "or a lower --target-precision)")
    print(f"\nwrote {', '.join(str(p) for p in paths.values())}")
    return 0
