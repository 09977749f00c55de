"""``flexstate info``: what a model file holds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flexstate_service.commands._common import no_rule_reason, per_cv

HELP = "show what a model file holds (config, actions, training metadata, arrays)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, metavar="MODEL", help="model file")
    p.add_argument("--json", action="store_true", help="print as JSON")


def run(args: argparse.Namespace) -> int:
    from flexstate.io.persist import load_model, read_header

    header = read_header(args.model)
    model = load_model(args.model)   # validates every array, not only the checksum
    header["model_id"] = model.model_id
    header["path"] = str(args.model)
    meta = header["meta"] or {}
    header["estimates"] = meta.get("estimates")
    _learning(header, model, meta)
    if args.json:
        print(json.dumps(header, indent=2, default=str))
        return 0
    if header["method"] == "flex":
        _print_flex(args, header, model)
        return 0
    if header["method"] == "events":
        _print_events(args, header, model)
        return 0
    cfg = header["config"]
    f = cfg["features"]
    print(f"{args.model}: flexstate model {model.model_id} (format v{header['format_version']}, "
          f"sha256 {header['sha256'][:16]}…)")
    print(f"  actions : {', '.join(header['actions'])}")
    print(f"  features: M={f['n_keypoints']} bins={f['n_r']}x{f['n_theta']} "
          f"canny={'full' if f['hysteresis'] else 'no hysteresis'} (threshold {f['canny_high']})")
    print(f"  model   : stride={cfg['stride']} K={cfg['n_shapemes']} Q={cfg['n_components']} "
          f"R={cfg['n_states']} pseudo_count={cfg['pseudo_count']}")
    d = cfg["decision"]
    if meta.get("backoff"):
        print(f"  back-off: trained as flex; {meta['backoff']}")
        print("  decision: final only (no early decision)")
    else:
        print(f"  decision: posterior >= {d['threshold']} for {d['k']} frames, after {d['min_frames']}")
    _print_tail(header, meta, ("data", "counts", "n_frames", "n_shape_contexts", "frame_shape", "trained_at",
                               "train_accuracy", "train_seconds", "libraries"))
    return 0


def _learning(header: dict, model, meta: dict) -> None:
    """What the model has learnt from: per action every episode and those learnt
    while serving, and its lineage (the model it was learnt from, and that one's ancestors)."""
    from flexstate.learning import episode_counts

    training = getattr(model, "training", None)
    header["training_episodes"], header["online_episodes"] = episode_counts(meta, training)
    header["keeps_training_episodes"] = training is not None
    header["learnt_from"] = meta.get("learnt_from")
    header["lineage"] = list(meta.get("lineage") or [])
    header["refits"] = int(meta.get("refits", 0))
    # What the served read-out (or counts) was fitted on, of what is kept, and the gate's word.
    header["kept_episodes"] = None if training is None else len(training)
    header["fitted_on"] = None if training is None else training.n_fitted()
    header["suspect_episodes"] = None if training is None else sum(e.suspect for e in training.episodes)
    header["version"] = meta.get("version")
    header["gate"] = meta.get("gate")
    header["refits_refused"] = int(meta.get("refits_refused", 0))
    header["last_refused"] = meta.get("last_refused")
    header["refit_pending"] = bool(meta.get("refit_pending"))
    header["versions"] = _versions(Path(header.get("path") or ""))


def _versions(path: Path) -> list[dict]:
    """The numbered versions and refused refits kept beside a learnt file (``serve --learn-to``)."""
    from flexstate.errors import ModelFileError
    from flexstate.io.persist import read_header
    from flexstate_service.learner import Versions

    v = Versions(path)
    out = []
    for kind in ("v", "refused-"):
        for n, p in v.numbered(kind):
            try:
                meta = read_header(p)["meta"] or {}
            except ModelFileError as exc:
                out.append({"version": n, "refused": kind != "v", "path": str(p), "error": str(exc)})
                continue
            g = meta.get("gate") if kind == "v" else None
            out.append({"version": n, "refused": kind != "v", "path": str(p),
                        "model_id": (g or {}).get("model_id"), "learnt_from": meta.get("learnt_from"),
                        "refits": int(meta.get("refits", 0)), "gate": g})
    return out


def _print_learning(header: dict) -> None:
    def fmt(c: dict) -> str:
        return ", ".join(f"{a} {n}" for a, n in c.items()) or "none"

    print(f"  episodes: {fmt(header['training_episodes'])} (learnt while serving: {fmt(header['online_episodes'])})"
          + ("" if header["keeps_training_episodes"] else "; its training episodes are not kept (older file)"))
    if header["learnt_from"]:
        print(f"  learnt from: {header['learnt_from']} ({len(header['lineage'])} versions back to "
              f"{header['lineage'][0]}; {header['refits']} refits)")
    if header["kept_episodes"] is not None:
        print(f"  read-out fitted on {header['fitted_on']} of {header['kept_episodes']} kept episodes"
              f" ({header['suspect_episodes']} told outcomes suspect)")
    g = header["gate"]
    if g:
        print(f"  gate    : {_gate_line(g)}")
    if header["refits_refused"]:
        last = header["last_refused"] or {}
        print(f"  refits refused: {header['refits_refused']} (last: {_gate_line(last)}"
              + (f"; kept aside in {last['kept_aside']}" if last.get("kept_aside") else "") + ")")
    if header["refit_pending"]:
        print("  refit pending: the daemon stopped before its refit was done; the next `serve --learn` refits first")
    for v in header["versions"]:
        name = f"{'refused' if v['refused'] else 'version'} {v['version']}"
        if "error" in v:
            print(f"  {name:<16}: {v['path']} ({v['error']})")
            continue
        gate = f"; {_gate_line(v['gate'])}" if v.get("gate") else ""
        print(f"  {name:<16}: {v['path']} (learnt from {v['learnt_from'] or '-'}, {v['refits']} refits{gate})")


def _gate_line(g: dict) -> str:
    if g.get("current") is None:
        return f"passed: {g.get('reason')}"
    return (f"{'passed' if g.get('passed') else 'refused'}, candidate {g['candidate']:.2f} against serving "
            f"{g['current']:.2f} ({g['candidate_right']} and {g['current_right']} of {g['n']} right: "
            f"{g['n_trusted']} trained, {g['n_told']} told; {g['n_suspect']} suspect left out)")


def _print_tail(header: dict, meta: dict, keys: tuple[str, ...] = (
        "data", "counts", "n_frames", "frame_shape", "trained_at", "train_seconds", "libraries")) -> None:
    """What every method's info ends with: the episodes learnt from, the training metadata,
    the arrays."""
    _print_learning(header)
    for key in keys:
        if key in meta:
            print(f"  {key:<16}: {meta[key]}")
    for name, a in header["arrays"].items():
        print(f"  array {name:<18} {a['dtype']} {tuple(a['shape'])}")


def _print_flex(args: argparse.Namespace, header: dict, model) -> None:
    from flexstate.methods.flex.flexmethod import describe_scenes

    cfg, meta = header["config"], header["meta"] or {}
    print(f"{args.model}: flexstate model {model.model_id} (method flex, format v{header['format_version']}, "
          f"sha256 {header['sha256'][:16]}…)")
    print(f"  actions : {', '.join(header['actions'])}")
    print(f"  features: silhouettes of a {model.polarity}-object mask and a change mask "
          f"(threshold {cfg['mask_threshold']}), with velocities over "
          f"{' and '.join(str(lag) for lag in model.config.lags)} processed frames; stride {cfg['stride']}")
    print(f"  read-out: per-time regressions over {model.readout.horizon} processed frames, "
          f"cross-validated evidence weights and calibration")
    est = meta.get("estimates") or {}
    if est.get("threshold") is None:
        print(f"  decision: no early decisions ({no_rule_reason(est, cfg['target_precision'])}); final decision only")
    else:
        print(f"  decision: belief >= {est['threshold']:.2f} for {model.rule.k} frames after {model.rule.min_frames}; "
              f"estimated precision {est['precision']:.2f} (95% CI {est['precision_low']:.2f}-"
              f"{est['precision_high']:.2f}, {est['right']}/{est['n_fired']}{per_cv(est)}), fires on {est['fired']:.0%}, "
              f"at {est['earliness']:.0%} of a sequence on average")
    print(f"  {describe_scenes(model)}")
    _print_tail(header, meta)


def _print_events(args: argparse.Namespace, header: dict, model) -> None:
    meta = header["meta"] or {}
    est = meta.get("estimates") or {}
    print(f"{args.model}: flexstate model {model.model_id} (method events, format v{header['format_version']}, "
          f"sha256 {header['sha256'][:16]}…)")
    print(f"  actions : {', '.join(header['actions'])}")
    if model.reader == "shape":
        print("  features: the folded shape on every frame at 64x64 (the final outline against the flat object: "
              "size, extent, place, symmetry, solidity, edge angle; the folds and which came last; shading)")
        classifier = "one diagonal Gaussian per action"
    else:
        print("  features: fold events on every frame at 64x64 (folds, where the largest comes, changes with no "
              "arm at the border, the largest undoing within a fold)")
        classifier = "3 nearest neighbours"
    cands = est.get("candidates")
    chosen = (" (chosen over " + ", ".join(f"{k} {v:.2f}" for k, v in cands.items() if k != model.reader) + ")"
              if cands and len(cands) > 1 else "")
    print(f"  read-out: {classifier} on {len(model.readout.y_)} training episodes; leave-one-out "
          f"balanced accuracy {est.get('loo_balanced_accuracy')}{chosen}; novel beyond a standardised distance of "
          f"{float(model.readout.novelty_[0]):.2f} to the nearest")
    prec = est.get("precision_per_action") or {}
    early = {k: v for k, v in (est.get("early_by_stage") or {}).items() if v}
    print(("  decision: early " + "; ".join(f"{k}: " + ", ".join(f"{a} {p:.2f}" for a, p in v.items())
                                            for k, v in early.items())
           + " (the stage's precision out of fold); final" if early else "  decision: final only")
          + "; its probability is the answer's precision out of fold ("
          + ", ".join(f"{a} {p:.2f}" for a, p in prec.items()) + ")")
    _print_tail(header, meta)
