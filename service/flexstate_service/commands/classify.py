"""``flexstate classify``: the predicted action, final posterior and early decision of each
video or frame folder.

Each file is read and classified on its own (its answer is the same alone, in any batch and
in the daemon); a file that cannot be read or does not fit the model is reported on stderr
and skipped, the others are answered, and the exit status is 1 if any file failed. A video
that is damaged (decoding stops before its declared end) or too short beside the model's
training episodes is answered ``unknown`` with that reason: what is left of it would be a
coin toss printed as an answer.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "classify videos or frame folders with a trained model"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, metavar="MODEL", help="model file from `flexstate train`")
    p.add_argument("paths", type=Path, nargs="+", metavar="PATH",
                   help="video files, frame folders, or folders of videos")
    p.add_argument("--stride", type=int, help="use every N-th frame (default: the model's training stride)")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per input per line: path, action, posterior, decision_frame, "
                        "decision_action, decision_probability, novel, ...")


def _expand(paths: list[Path]) -> list[Path]:
    """A folder that holds videos (not frames) stands for its videos; a dataset folder
    (DATA/<action>/<video>) for all of them."""
    from flexstate.io.data import is_sequence

    out: list[Path] = []
    for p in paths:
        if p.is_dir() and not is_sequence(p):    # images beside videos (a preview.png): not frames
            inner = sorted(q for q in p.iterdir() if is_sequence(q) and q.is_file())
            if not inner:   # a dataset folder DATA/<action>/<video>: its videos
                inner = sorted(q for d in sorted(p.iterdir()) if d.is_dir()
                               for q in d.iterdir() if is_sequence(q) and q.is_file())
            if inner:
                out += inner
                continue
        out.append(p)
    return out


def run(args: argparse.Namespace) -> int:
    from flexstate.errors import ConfigError, FlexstateError
    from flexstate.io.data import (
        BadSequence,
        frame_size_problem,
        read_frames,
        too_short,
        typical_frames,
    )
    from flexstate.io.persist import load_model
    from flexstate_service.commands._common import progress_bar, say_path

    model = load_model(args.model)
    stride = args.stride if args.stride is not None else model.stride
    if stride < 1:
        raise ConfigError(f"--stride {stride}: must be >= 1")
    paths = _expand(list(args.paths))
    width = max(len(str(p)) for p in paths)
    usual = typical_frames(model.meta, model.stride)
    failed = 0
    with progress_bar(len(paths), "classifying") as bar:
        for path in paths:
            bar.update(1)
            try:
                frames = read_frames(path, stride, whole=True)
                wrong = frame_size_problem(frames.shape[1:], model.frame_shape, "the model's training frames")
                if wrong:
                    raise BadSequence(path, "frame_size", wrong)
                short = too_short(len(frames) * stride, usual)
                if short:
                    raise BadSequence(path, "too_short", short)
                res = model.classify_frames(frames, frame_numbers=_numbers(len(frames), stride))
            except BadSequence as exc:
                if exc.reason not in UNKNOWN_REASONS:
                    failed += 1
                    print(f"flexstate classify: {say_path(path, exc)}", file=sys.stderr, flush=True)
                    continue
                _print_unknown(args, model, path, exc, stride, width)
                continue
            except (FlexstateError, ValueError, OSError) as exc:
                failed += 1
                print(f"flexstate classify: {say_path(path, exc)}", file=sys.stderr, flush=True)
                continue
            _print(args, model, path, res, len(frames), stride, width)
    if failed:
        print(f"flexstate classify: {failed} of {len(paths)} inputs failed", file=sys.stderr)
    return 1 if failed else 0


UNKNOWN_REASONS = ("damaged", "too_short")   # answered unknown; an unreadable file is an error


def _print_unknown(args, model, path, bad, stride, width) -> None:
    """The answer to a video with too little of it to read: unknown, and why."""
    from flexstate.methods.method import UNKNOWN

    if args.json:
        print(json.dumps({
            "path": str(path), "action": UNKNOWN, "reason": bad.reason, "detail": bad.detail,
            "posterior": None, "probability": None, "decision_frame": None, "decision_action": None,
            "decision_probability": None, "novel": False, "early": UNKNOWN, "unknown_reason": bad.reason,
            "log_likelihood": None, "processed": 0,
            "stride": stride, "method": model.method, "model_id": model.model_id,
        }), flush=True)
        return
    print(f"{str(path):<{width}}  {UNKNOWN:<12} {bad.reason}: {bad.detail}", flush=True)


def _numbers(n: int, stride: int):
    import numpy as np

    return np.arange(n) * stride


def _print(args, model, path, res, n, stride, width) -> None:
    d, fin = res.decision, res.final
    if args.json:
        print(json.dumps({
            "path": str(path), "action": res.action, "reason": None, "posterior": res.posterior,
            "probability": fin.probability if fin else None,
            "decision_frame": d.frame if d else None,
            "decision_action": d.action if d else None,
            "decision_probability": d.probability if d else None,
            "novel": bool(res.novel),
            # no early decision could come, and why ("novel_scene": a scene unlike every known one)
            "early": "unknown" if res.unknown_reason else None, "unknown_reason": res.unknown_reason,
            "log_likelihood": {a: float(v) for a, v in zip(model.actions, res.log_likelihood, strict=True)},
            "processed": n, "stride": stride, "method": model.method, "model_id": model.model_id,
        }), flush=True)
        return
    post = "  ".join(f"{a}={p:.3f}" for a, p in res.posterior.items())
    early = (f"early: {d.action} at frame {d.frame} (p={d.probability:.2f})" if d
             else f"early: unknown ({res.unknown_reason})" if res.unknown_reason else "early: no decision")
    novel = ("  NOVEL (unlike every training episode)" if res.novel and not res.unknown_reason
             else "  (a scene unlike every training scene: no early decision)" if res.unknown_reason else "")
    print(f"{str(path):<{width}}  {res.action:<12} {post}   {early}{novel}", flush=True)
