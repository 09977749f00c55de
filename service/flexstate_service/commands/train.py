"""``flexstate train``: fit a model on a folder of labelled videos and write the model file."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import time
from pathlib import Path

from flexstate_service.commands._common import add_model_flags, config_from_args, load_sequences

HELP = "train a model from a folder of labelled videos (DATA/<action>/<sequence>)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder DATA/<action>/<sequence>")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="MODEL",
                   help="model file to write (e.g. model.flexmodel)")
    add_model_flags(p)
    p.add_argument("--json", action="store_true", help="print the training summary as JSON")


def run(args: argparse.Namespace) -> int:
    from flexstate.classify import extract_features, fit_from_features
    from flexstate.data import find_dataset
    from flexstate.errors import DatasetError
    from flexstate.persist import library_versions, save_model
    from flexstate_service.commands._common import progress_bar

    cfg = config_from_args(args)
    ds = find_dataset(args.data)
    t0 = time.perf_counter()
    paths = [s.path for s in ds.sequences]
    labels = ds.labels()
    frames, numbers = load_sequences(paths, cfg.stride)
    shapes = {f.shape[1:] for f in frames}
    with progress_bar(len(frames), "shape contexts") as bar:
        feats = extract_features(frames, cfg, frame_numbers=numbers, progress=bar.update)
    n_valid = sum(int((~f.missing).sum()) for f in feats)
    if n_valid < max(cfg.n_states, cfg.n_components + 1):
        raise DatasetError(f"{args.data}: only {n_valid} frames with at least "
                           f"{cfg.features.min_edge_points} edge points; check the videos show the object")
    meta = {
        "data": str(Path(args.data).resolve()),
        "counts": ds.counts(),
        "n_sequences": len(paths),
        "n_frames": int(sum(len(f) for f in frames)),
        "n_missing_frames": int(sum(int(f.missing.sum()) for f in feats)),
        "n_shape_contexts": n_valid * cfg.features.n_keypoints,
        "frame_shape": [int(s) for s in frames[0].shape[1:3]],
        "trained_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "libraries": library_versions(),
    }
    if len(shapes) > 1:
        meta["frame_shapes"] = sorted([list(s) for s in shapes])
    model = fit_from_features(feats, labels, cfg, actions=ds.actions, meta=meta)
    # Resubstitution accuracy: an optimistic sanity check, not a measure of generalisation.
    correct = 0
    for f, lab in zip(feats, labels, strict=True):
        correct += model.classify_features(f).action == lab
    model.meta["train_accuracy"] = correct / len(labels)
    model.meta["train_seconds"] = round(time.perf_counter() - t0, 3)
    save_model(model, args.output)
    summary = {"model": str(args.output), "model_id": model.model_id, "actions": list(ds.actions),
               "counts": meta["counts"], "frames": meta["n_frames"],
               "shape_contexts": meta["n_shape_contexts"], "stride": cfg.stride,
               "train_accuracy": model.meta["train_accuracy"],
               "seconds": model.meta["train_seconds"]}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {args.output} (model {model.model_id})")
        print(f"  actions: {', '.join(f'{a} ({n})' for a, n in meta['counts'].items())}")
        print(f"  frames: {meta['n_frames']} at stride {cfg.stride}, {meta['n_missing_frames']} missing; "
              f"shape contexts: {meta['n_shape_contexts']}")
        print(f"  M={cfg.features.n_keypoints} K={cfg.n_shapemes} R={cfg.n_states} Q={cfg.n_components}"
              f"  training accuracy (on the training set): {model.meta['train_accuracy']:.2f}")
        print(f"  {model.meta['train_seconds']:.1f} s")
    return 0
