"""``flexstate train``: fit a model on a folder of labelled videos and write the model file."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import time
from pathlib import Path

from flexstate_service.commands._common import (
    add_model_flags,
    config_from_args,
    load_dataset,
    per_cv,
)

HELP = "train a model from a folder of labelled videos (DATA/<action>/<sequence>)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder DATA/<action>/<sequence>")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="MODEL",
                   help="model file to write (e.g. model.flexmodel)")
    add_model_flags(p)
    p.add_argument("--no-backoff", action="store_true",
                   help="flex: keep the silhouette read-out even where it gains no evidence out of fold "
                        "(default: back off to the paper's shape HMM there, final decisions only)")
    p.add_argument("--no-events", action="store_true",
                   help="flex, --preset static: never serve a still-scene reader (the fold events or the folded "
                        "shape; default: serve the better of them where its leave-one-out balanced accuracy on "
                        "the training episodes reaches 0.7)")
    p.add_argument("--json", action="store_true", help="print the training summary as JSON")


def _check_output(path: Path) -> None:
    """Fail before training, not after it, when the model cannot be written."""
    from flexstate.errors import ConfigError

    folder = path.resolve().parent
    if not folder.is_dir():
        raise ConfigError(f"-o {path}: folder {folder} does not exist; create it first")
    if path.is_dir():
        raise ConfigError(f"-o {path}: is a folder; give a file name such as {path / 'model.flexmodel'}")
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"-o {path}: folder {folder} is not writable")


def _meta(args: argparse.Namespace, ds, frames) -> dict:
    from flexstate.io.persist import library_versions

    meta = {
        "data": str(Path(args.data).resolve()),
        "counts": ds.counts(),
        "n_sequences": len(frames),
        "n_frames": int(sum(len(f) for f in frames)),
        "frame_shape": [int(s) for s in frames[0].shape[1:3]],
        "trained_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "libraries": library_versions(),
    }
    if ds.left_out:      # one frame size: the loader left the others out, named
        meta["left_out"] = {str(b.path): b.reason for b in ds.left_out}
    return meta


def run(args: argparse.Namespace) -> int:
    import sys

    try:
        return _run(args)
    except KeyboardInterrupt:
        # The model file is written atomically at the end: an interrupted train leaves none.
        print(f"flexstate train: interrupted; no model written ({args.output} unchanged)", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    from flexstate.io.data import find_dataset
    from flexstate.io.persist import save_model
    from flexstate_service.commands._common import flex_config_from_args

    _check_output(args.output)
    # The flags' values checked before any video is read (each path builds its config again).
    flex_config_from_args(args) if args.method == "flex" else config_from_args(args)
    ds = find_dataset(args.data)
    t0 = time.perf_counter()
    if args.method == "flex":
        model, summary = _train_flex(args, ds)
    else:
        model, summary = _train_paper(args, ds)
    lines = summary.pop("_lines")
    ds = summary.pop("_ds")        # the sequences kept: the left-out ones named
    model.meta["train_seconds"] = round(time.perf_counter() - t0, 3)
    save_model(model, args.output)
    summary.update({"model": str(args.output), "model_id": model.model_id, "method": model.method,
                    "actions": list(ds.actions), "counts": ds.counts(), "stride": model.stride,
                    "frames": model.meta["n_frames"],
                    "left_out": [{"path": str(b.path), "reason": b.reason, "detail": b.detail}
                                 for b in ds.left_out],
                    "seconds": model.meta["train_seconds"]})
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"wrote {args.output} (model {model.model_id}, method {model.method})")
    print(f"  actions: {', '.join(f'{a} ({n})' for a, n in ds.counts().items())}")
    asked = args.stride or (config_from_args(args).stride if args.method == "paper" else
                            flex_config_from_args(args).stride)
    why = (f" (the {model.method} reader reads every frame; stride {asked} is the preset's for the "
           "silhouette read-out)" if model.stride != asked else "")
    print(f"  frames: {model.meta['n_frames']} at stride {model.stride}{why}")
    if ds.left_out:
        from collections import Counter

        why = Counter(b.reason for b in ds.left_out)
        print(f"  left out: {len(ds.left_out)} of {len(ds.left_out) + len(ds.sequences)} sequences "
              f"({', '.join(f'{n} {r}' for r, n in sorted(why.items()))}; named above)")
    for line in lines:
        print(f"  {line}")
    print(f"  {model.meta['train_seconds']:.1f} s")
    return 0


def _train_flex(args: argparse.Namespace, ds):
    from flexstate.methods.flex.backoff import served
    from flexstate.methods.flex.flexmethod import FlexMethodModel, describe_scenes
    from flexstate_service.commands._common import (
        flex_config_from_args,
        no_rule_reason,
        progress_bar,
        stage,
    )

    cfg = flex_config_from_args(args)
    ds, frames, _ = load_dataset(ds, cfg.stride)
    meta = _meta(args, ds, frames)
    stage(f"silhouettes of {len(frames)} sequences, then the read-out cross-validated over "
          f"{cfg.cv_repeats} fold assignments")
    done = [0]

    def progress(n: int) -> None:
        bar.update(n)
        done[0] += n
        if done[0] == len(frames):     # the silent part begins: say so
            stage("fitting the read-out (cross-validated)")

    with progress_bar(len(frames), "silhouettes") as bar:
        model = FlexMethodModel.fit(frames, ds.labels(), cfg, actions=ds.actions, meta=meta,
                                    progress=progress, groups=ds.scenes())
    est = model.meta["estimates"]
    if est.get("threshold") is None:
        rule = f"early decisions: none ({no_rule_reason(est, cfg.target_precision)}); only the final decision is made"
    else:
        rule = (f"early decisions: belief >= {est['threshold']:.2f} for {model.rule.k} frames, after "
                f"{model.rule.min_frames}; estimated precision {est['precision']:.2f} "
                f"(95% CI {est['precision_low']:.2f}-{est['precision_high']:.2f}, {est['right']}/{est['n_fired']} "
                f"out of fold{per_cv(est)}), fired on {est['fired']:.0%} at {est['earliness']:.0%} of the sequence on average")
    lines = [f"object polarity: {model.polarity}; cross-validated log loss {est['cv_log_loss']:.3f}", rule,
             describe_scenes(model)]
    summary = {"estimates": est, "polarity": model.polarity, "backoff": None, "events": None}
    events = None
    if args.preset == "static" and not args.no_events:
        events, line = _events(args, ds, meta, cfg)
        summary["events"] = events.meta["estimates"]
        lines.append(line)
    what = served(events is not None and events.meta["estimates"]["chosen"], model, not args.no_backoff)
    if what == "still":
        return events, {**summary, "_lines": lines[-1:], "_ds": ds}
    if what == "backoff":
        paper, why = _backoff(args, ds, frames, meta)
        if paper is None:
            lines.append(f"back-off: not possible ({why}); the silhouette read-out answers, at 1/A throughout")
        else:
            model = paper
            summary["backoff"] = model.meta["backoff"]
            lines = [line for line in lines if line.startswith("still-scene readers:")] + [
                     f"back-off: {model.meta['backoff']}",
                     f"  (paper M={model.config.features.n_keypoints} K={model.config.n_shapemes} "
                     f"R={model.config.n_states} Q={model.config.n_components}; --no-backoff keeps the "
                     "silhouette read-out)"]
    return model, {**summary, "_lines": lines, "_ds": ds}


def _events(args: argparse.Namespace, ds, meta: dict, cfg):
    """The fold-event reader fitted on every frame (flexstate.methods.events.events), and the line that says
    whether train serves it (its leave-one-out balanced accuracy reaches CHOOSE_AT)."""
    import numpy as np

    from flexstate.methods.events.eventmethod import EventMethodModel, still_features_of_videos
    from flexstate.methods.events.events import CHOOSE_AT
    from flexstate_service.commands._common import progress_bar

    with progress_bar(len(ds.sequences), "still-scene readers (every frame)") as bar:
        numbers, lengths = still_features_of_videos([s.path for s in ds.sequences], progress=bar.update)
    y = np.array([ds.actions.index(lab) for lab in ds.labels()])
    events = EventMethodModel.fit_best(numbers, y, actions=ds.actions, config=cfg,
                                       meta=dict(meta, n_frames=int(sum(lengths))),
                                       target=getattr(args, "target_precision", None))
    est = events.meta["estimates"]
    est["chosen"] = events.readout.wins
    prec = ", ".join(f"{a} {p:.2f}" for a, p in est["precision_per_action"].items())
    cands = ", ".join(f"{k} {v:.2f}" for k, v in est["candidates"].items())
    name = {"events": "the fold-event reader", "shape": "the folded-shape reader"}[events.reader]
    if est["chosen"]:
        early = {k: v for k, v in (est.get("early_by_stage") or {}).items() if v}
        when = ("early decisions " + "; ".join(f"{k}: " + ", ".join(f"{a} {p:.2f}" for a, p in v.items())
                                               for k, v in early.items()) + ", then final ones"
                if early else "final decisions only")
        return events, (f"still-scene readers: leave-one-out balanced accuracy {cands}; serving {name} "
                        f"({est['loo_balanced_accuracy']:.2f} >= {CHOOSE_AT}; every frame; {when}, "
                        f"with the precision of the answer out of fold: {prec}); --no-events keeps the "
                        "silhouette read-out")
    return events, (f"still-scene readers: leave-one-out balanced accuracy {cands}; the best "
                    f"< {CHOOSE_AT}: not served")


def _backoff(args: argparse.Namespace, ds, frames, meta: dict):
    """The paper's shape HMM on the same frames, final decisions only (flexstate.methods.flex.backoff), or
    (None, why) where the frames have too few edges for it."""
    import numpy as np

    from flexstate.methods.flex.backoff import BACKOFF_REASON, final_only
    from flexstate.methods.paper.classify import extract_features, fit_from_features
    from flexstate_service.commands._common import progress_bar

    pcfg = config_from_args(args)
    numbers = [np.arange(len(f)) * pcfg.stride for f in frames]
    with progress_bar(len(frames), "shape contexts (back-off)") as bar:
        feats = extract_features(frames, pcfg, frame_numbers=numbers, progress=bar.update)
    why = _too_few_edges(feats, pcfg)
    if why is not None:
        return None, why
    paper = fit_from_features(feats, ds.labels(), pcfg, actions=ds.actions, meta=dict(meta))
    return final_only(paper, BACKOFF_REASON), None


def _too_few_edges(feats, cfg) -> str | None:
    """Why the paper's pipeline cannot be fitted on these shape contexts (too few frames with
    enough edge points for its codebook, PCA and states), or None."""
    n_valid = sum(int((~f.missing).sum()) for f in feats)
    if n_valid * cfg.features.n_keypoints < cfg.n_shapemes or n_valid < max(cfg.n_states, cfg.n_components + 1):
        return f"only {n_valid} frames with at least {cfg.features.min_edge_points} edge points"
    return None


def _train_paper(args: argparse.Namespace, ds):
    from flexstate.errors import DatasetError
    from flexstate.methods.paper.classify import extract_features, fit_from_features
    from flexstate_service.commands._common import progress_bar, stage

    cfg = config_from_args(args)
    ds, frames, numbers = load_dataset(ds, cfg.stride)
    labels = ds.labels()
    with progress_bar(len(frames), "shape contexts") as bar:
        feats = extract_features(frames, cfg, frame_numbers=numbers, progress=bar.update)
    why = _too_few_edges(feats, cfg)
    if why is not None:
        raise DatasetError(f"{args.data}: {why}; check the videos show the object")
    n_valid = sum(int((~f.missing).sum()) for f in feats)
    meta = _meta(args, ds, frames)
    meta.update({"n_missing_frames": int(sum(int(f.missing.sum()) for f in feats)),
                 "n_shape_contexts": n_valid * cfg.features.n_keypoints})
    stage(f"fitting shapemes (K={cfg.n_shapemes}), states (R={cfg.n_states}) and one HMM per action")
    model = fit_from_features(feats, labels, cfg, actions=ds.actions, meta=meta)
    # Resubstitution accuracy: an optimistic sanity check, not a measure of generalisation.
    correct = sum(model.classify_features(f).action == lab for f, lab in zip(feats, labels, strict=True))
    model.meta["train_accuracy"] = correct / len(labels)
    lines = [f"shape contexts: {meta['n_shape_contexts']}, {meta['n_missing_frames']} frames missing",
             f"M={cfg.features.n_keypoints} K={cfg.n_shapemes} R={cfg.n_states} Q={cfg.n_components}"
             f"  training accuracy (on the training set): {model.meta['train_accuracy']:.2f}"]
    return model, {"frames": meta["n_frames"], "shape_contexts": meta["n_shape_contexts"],
                   "train_accuracy": model.meta["train_accuracy"], "_lines": lines, "_ds": ds}
