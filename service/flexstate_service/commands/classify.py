"""``flexstate classify``: the predicted action, final posterior and early-decision frame of
each video or frame folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "classify videos or frame folders with a trained model"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, metavar="MODEL", help="model file from `flexstate train`")
    p.add_argument("paths", type=Path, nargs="+", metavar="PATH", help="video files or frame folders")
    p.add_argument("--stride", type=int, help="use every N-th frame (default: the model's training stride)")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per input per line: path, action, posterior, decision_frame, ...")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from flexstate.errors import ConfigError
    from flexstate.persist import load_model
    from flexstate_service.commands._common import load_sequences

    model = load_model(args.model)
    stride = args.stride if args.stride is not None else model.config.stride
    if stride < 1:
        raise ConfigError(f"--stride {stride}: must be >= 1")
    frames, numbers = load_sequences(args.paths, stride, desc="reading")
    rng = np.random.default_rng(model.config.seed)
    width = max(len(str(p)) for p in args.paths)
    for path, f, fn in zip(args.paths, frames, numbers, strict=True):
        res = model.classify_frames(f, rng, fn)
        d = res.decision
        if args.json:
            print(json.dumps({
                "path": str(path), "action": res.action, "posterior": res.posterior,
                "decision_frame": d.frame if d else None,
                "decision_action": d.action if d else None,
                "decision_probability": d.probability if d else None,
                "log_likelihood": {a: float(v) for a, v in zip(model.actions, res.log_likelihood, strict=True)},
                "processed": len(f), "stride": stride,
            }), flush=True)
        else:
            post = "  ".join(f"{a}={p:.3f}" for a, p in res.posterior.items())
            early = (f"early: {d.action} at frame {d.frame} (p={d.probability:.2f})" if d
                     else "early: no decision")
            print(f"{str(path):<{width}}  {res.action:<12} {post}   {early}", flush=True)
    return 0
