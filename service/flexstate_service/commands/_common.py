"""Pieces shared by the learning subcommands: preset/flag handling and dataset loading."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["add_model_flags", "config_from_args", "flex_config_from_args", "load_sequences", "load_dataset",
           "per_cv", "progress_bar", "say_path"]


def say_path(path: object, exc: BaseException) -> str:
    """``path: message``, the path once: most of flexstate's errors already begin with it."""
    msg = str(exc)
    return msg if msg.startswith(str(path)) else f"{path}: {msg}"


def per_cv(estimates: dict) -> str:
    """How the counts of a repeated cross-validation read (they are means over its repeats)."""
    r = int(estimates.get("repeats") or 1)
    return f", a mean over {r} cross-validations" if r > 1 else ""


def no_rule_reason(estimates: dict, target: float) -> str:
    """Why a flex model makes no early decision, in the words train and info print."""
    from flexstate.methods.stopping import MIN_FIRED, min_decisions

    need, n = estimates.get("min_decisions"), estimates.get("n")
    if need is not None and n is not None and n < need:
        # the highest target (two decimals, >= 0.5 as the flag allows) these episodes can show
        lower = next((t / 100 for t in range(int(float(target) * 100) - 1, 49, -1)
                      if min_decisions(t / 100) <= n), None)
        hint = f"; train on {need} or more, or lower --target-precision to {lower:.2f}" if lower else ""
        return (f"a rule needs at least {need} cross-validated decisions to show precision {float(target):.2f}, "
                f"and there are {n} training episodes{hint}")
    return f"no rule reached precision {float(target):.2f} out of fold on at least {need or MIN_FIRED} episodes"


def add_model_flags(p: argparse.ArgumentParser, *, method: bool = True) -> None:
    """--method, --preset and the methods' parameters; a flag given overrides the preset."""
    if method:
        p.add_argument("--method", choices=["flex", "paper"], default="flex",
                       help="flex (default): flexstate's own method (object masks, silhouette numbers, "
                            "a calibrated read-out over time, early decisions with a stated precision, "
                            "'unknown' for novel episodes); paper: the paper's pipeline, exactly")
    p.add_argument("--preset", choices=["dynamic", "static"], default="dynamic",
                   help="dynamic = stride 3 (paper: M=128, K=32, R=13, Q=5); "
                        "static = stride 5 (paper: M=250, K=32, R=11, Q=7; a still-scene reader train "
                        "may serve there reads every frame, stride 1) (default: dynamic)")
    p.add_argument("--target-precision", type=float,
                   help="flex: early decisions must be right this often, estimated by cross-validation "
                        "on the training data; it abstains (only the final decision) otherwise (default 0.9; "
                        "the folded shape's early decisions on still scenes: 0.8)")
    p.add_argument("--stride", type=int, help="use every N-th source frame")
    p.add_argument("--keypoints", "-M", type=int, help="key points per frame (M)")
    p.add_argument("--shapemes", "-K", type=int, help="k-means codebook size (K)")
    p.add_argument("--states", "-R", type=int, help="GMM components = HMM states (R)")
    p.add_argument("--components", "-Q", type=int, help="PCA dimensions (Q)")
    p.add_argument("--pseudo-count", type=float, help="additive smoothing of transition counts "
                   "(0 = the paper's pure counts; default 0.1)")
    p.add_argument("--learned-prior", action="store_true", default=None,
                   help="count the start state distribution instead of the paper's uniform one")
    p.add_argument("--seed", type=int, help="random seed (key-point starts, k-means, GMM)")


# A config field's name -> the flag that sets it, for errors in the words the user typed.
FLAG_OF = {"stride": "--stride", "seed": "--seed", "target_precision": "--target-precision",
           "n_shapemes": "--shapemes/-K", "n_states": "--states/-R", "n_components": "--components/-Q",
           "n_keypoints": "--keypoints/-M", "min_edge_points": "--keypoints/-M",
           "pseudo_count": "--pseudo-count", "learned_prior": "--learned-prior"}


def _replaced(cfg, changes: dict):
    """``cfg.replace(**changes)``; a value it refuses is named by its flag, not its field
    (``--target-precision 1.5: must be in [0.5, 1)``, not ``target_precision=1.5: ...``)."""
    from flexstate.errors import ConfigError

    try:
        return cfg.replace(**changes)
    except ConfigError as exc:
        msg = str(exc)
        field, sep, rest = msg.partition("=")
        if sep and field in FLAG_OF:
            value, _, why = rest.partition(": ")
            raise ConfigError(f"{FLAG_OF[field]} {value}: {why}") from None
        raise


def flex_config_from_args(args: argparse.Namespace):
    from flexstate.config import flex_preset
    from flexstate.errors import ConfigError

    paper_only = [f"--{f.replace('_', '-')}" for f in ("keypoints", "shapemes", "states", "components",
                                                        "pseudo_count", "learned_prior")
                  if getattr(args, f, None) is not None]
    if paper_only:
        raise ConfigError(f"{', '.join(paper_only)}: the paper method's parameters; add --method paper")
    cfg = flex_preset(args.preset)
    changes = {k: getattr(args, f) for f, k in (("stride", "stride"), ("seed", "seed"),
                                                ("target_precision", "target_precision"))
               if getattr(args, f, None) is not None}
    return _replaced(cfg, changes) if changes else cfg


def config_from_args(args: argparse.Namespace):
    from flexstate.config import preset

    cfg = preset(args.preset)
    changes = {}
    for flag, field in (("stride", "stride"), ("shapemes", "n_shapemes"), ("states", "n_states"),
                        ("components", "n_components"), ("pseudo_count", "pseudo_count"),
                        ("learned_prior", "learned_prior"), ("seed", "seed")):
        value = getattr(args, flag, None)
        if value is not None:
            changes[field] = value
    if getattr(args, "keypoints", None) is not None:
        # The missing-frame threshold follows M: fewer edge pixels than key points is no shape.
        changes["features__n_keypoints"] = args.keypoints
        changes["features__min_edge_points"] = args.keypoints
    return _replaced(cfg, changes) if changes else cfg


def stage(text: str, command: str = "train") -> None:
    """One line on stderr as a long step begins: the bars show on a terminal only, and the
    fitting after them has none (about 10 s on two dozen episodes), so a pipe, a log or a
    terminal each sees that work goes on and which."""
    print(f"flexstate {command}: {text}", file=sys.stderr, flush=True)


def progress_bar(total: int, desc: str, unit: str = "seq"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                disable=None)  # None: shown on a terminal, silent in pipes and CI


def load_sequences(paths: Sequence[Path], stride: int, desc: str = "reading"):
    """Strided frames of each path, with a progress bar; (list of (T,H,W), list of frame numbers)."""
    import numpy as np

    from flexstate.io.data import read_frames

    frames, numbers = [], []
    with progress_bar(len(paths), desc) as bar:
        for p in paths:
            f = read_frames(p, stride)
            frames.append(f)
            numbers.append(np.arange(len(f)) * stride)
            bar.update(1)
    return frames, numbers


MIN_PER_ACTION = 2      # what every method needs of each action to be fitted


def load_dataset(ds, stride: int, command: str = "train", desc: str = "reading"):
    """Strided frames of every sequence of ``ds`` that can be used, the others named and left
    out, one line each on stderr: unreadable, damaged (decoding stops before the declared
    end), of another frame size than most of the set (the model's size), or short (under
    SHORT_FRACTION of the set's median length). Returns (the dataset of the kept sequences,
    with ``left_out`` filled, their frames, their frame numbers); DatasetError naming the
    counts when fewer than MIN_PER_ACTION of an action remain."""
    from collections import Counter

    import numpy as np

    from flexstate.errors import DatasetError
    from flexstate.io.data import BadSequence, frame_size_problem, read_frames, too_short

    got: list[tuple] = []          # (ref, frames) read whole
    bad: list[BadSequence] = []
    stage(f"reading {len(ds.sequences)} sequences at stride {stride}", command)
    with progress_bar(len(ds.sequences), desc) as bar:
        for ref in ds.sequences:
            try:
                got.append((ref, read_frames(ref.path, stride, whole=True)))
            except BadSequence as exc:
                bad.append(exc)
            except DatasetError as exc:     # e.g. a pixel type OpenCV reads but grey cannot hold
                msg = str(exc)
                bad.append(BadSequence(ref.path, "unreadable", msg.removeprefix(f"{ref.path}: ")))
            bar.update(1)
    if got:
        # The set's size is its most common one (ties: the first read); the rest is left out.
        shape = Counter(f.shape[1:] for _, f in got).most_common(1)[0][0]
        kept = []
        for ref, f in got:
            why = frame_size_problem(f.shape[1:], shape, "most of this data set's")
            if why:
                bad.append(BadSequence(ref.path, "frame_size", why))
            else:
                kept.append((ref, f))
        median = float(np.median([len(f) * stride for _, f in kept])) if kept else None
        got = []
        for ref, f in kept:
            why = too_short(len(f) * stride, median)
            if why:
                bad.append(BadSequence(ref.path, "too_short", why.replace("the episodes learnt from",
                                                                          "this data set's median")))
            else:
                got.append((ref, f))
    order = {ref.path: i for i, ref in enumerate(ds.sequences)}
    bad.sort(key=lambda b: order.get(b.path, 0))
    for b in bad:
        print(f"flexstate {command}: left out {b.path}: {b.reason}: {b.detail}", file=sys.stderr, flush=True)
    kept_ds = ds.keeping([ref for ref, _ in got], bad)
    counts = kept_ds.counts()
    if bad and min(counts.values()) < MIN_PER_ACTION:
        raise DatasetError(f"{ds.root}: {len(bad)} of {len(ds.sequences)} sequences left out (named above); "
                           f"too few remain ({', '.join(f'{a} {n}' for a, n in counts.items())}): every action "
                           f"needs at least {MIN_PER_ACTION}; replace or re-record the ones left out")
    frames = [f for _, f in got]
    return kept_ds, frames, [np.arange(len(f)) * stride for f in frames]
