"""``flexstate info``: what a model file holds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "show what a model file holds (config, actions, training metadata, arrays)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, metavar="MODEL", help="model file")
    p.add_argument("--json", action="store_true", help="print as JSON")


def run(args: argparse.Namespace) -> int:
    from flexstate.persist import load_model, read_header

    header = read_header(args.model)
    model = load_model(args.model)   # validates every array, not only the checksum
    header["model_id"] = model.model_id
    if args.json:
        print(json.dumps(header, indent=2, default=str))
        return 0
    cfg, meta = header["config"], header["meta"] or {}
    f = cfg["features"]
    print(f"{args.model}: flexstate model {model.model_id} (format v{header['format_version']}, "
          f"sha256 {header['sha256'][:16]}…)")
    print(f"  actions : {', '.join(header['actions'])}")
    print(f"  features: M={f['n_keypoints']} bins={f['n_r']}x{f['n_theta']} "
          f"canny={'full' if f['hysteresis'] else 'no hysteresis'} (threshold {f['canny_high']})")
    print(f"  model   : stride={cfg['stride']} K={cfg['n_shapemes']} Q={cfg['n_components']} "
          f"R={cfg['n_states']} pseudo_count={cfg['pseudo_count']}")
    d = cfg["decision"]
    print(f"  decision: posterior >= {d['threshold']} for {d['k']} frames, after {d['min_frames']}")
    for key in ("data", "counts", "n_frames", "n_shape_contexts", "frame_shape", "trained_at",
                "train_accuracy", "train_seconds", "libraries"):
        if key in meta:
            print(f"  {key:<16}: {meta[key]}")
    for name, a in header["arrays"].items():
        print(f"  array {name:<18} {a['dtype']} {tuple(a['shape'])}")
    return 0
