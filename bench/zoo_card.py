"""Write the card of a shipped model: python bench/zoo_card.py NAME WORKDIR (see make_zoo.sh)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from flexstate.io.persist import read_header

ROOT = Path(__file__).resolve().parents[1]


def main(name: str, work: Path) -> None:
    model = ROOT / "models" / "flexstate" / "io" / "zoo" / f"{name}.flexmodel"
    h = read_header(model)
    cfg, meta = h["config"], h["meta"]
    train = json.loads((work / f"{name}-train.json").read_text())
    rows = [json.loads(line) for line in (work / f"{name}-test.jsonl").read_text().splitlines()]
    truth = [Path(r["path"]).parent.name for r in rows]
    actions = h["actions"]
    recall = {a: sum(r["action"] == a and t == a for r, t in zip(rows, truth, strict=True))
              / max(1, truth.count(a)) for a in actions}
    fired = [(r, t) for r, t in zip(rows, truth, strict=True) if r["decision_frame"] is not None]
    early_acc = sum(r["decision_action"] == t for r, t in fired) / len(fired) if fired else None
    balanced = sum(recall.values()) / len(actions)
    n_scene = sum(r.get("unknown_reason") == "novel_scene" for r in rows)
    n_novel = sum(r["action"] == "unknown" for r in rows)
    early_right = sum(r["decision_action"] == t for r, t in fired)
    est = meta.get("estimates") or {}
    if h.get("method") == "flex":
        config_lines = [
            f"flexstate's own method (`--method flex`): silhouette numbers of an object mask (polarity "
            f"{cfg.get('polarity')}, chosen: {train.get('polarity')}) and a change mask, threshold {cfg['mask_threshold']}, "
            f"with velocities over {' and '.join(map(str, cfg.get('lags', [4])))} processed frames; a per-time "
            f"calibrated read-out, cross-validated over {cfg.get('cv_repeats', 1)} fold assignment(s); stride "
            f"{cfg['stride']}; early decisions for a target precision of {cfg['target_precision']}.",
            "", "Cross-validated on its training data (what `flexstate info` and `status` report): "
            + (f"early decisions at belief ≥ {est['threshold']:.2f}, estimated precision "
               f"{est['precision']:.2f} (95 % CI {est['precision_low']:.2f}-{est['precision_high']:.2f}), "
               f"fired on {est['fired']:.0%}, at {est['earliness']:.0%} of a sequence on average."
               if est.get("threshold") is not None else "no early-decision rule reached the target; "
               "final decisions only."),
        ]
        data_line = (f"- training: {meta['n_sequences']} sequences ({', '.join(f'{a} {n}' for a, n in meta['counts'].items())}), "
                     f"{meta['n_frames']} frames at stride {cfg['stride']}, frames {meta['frame_shape'][0]}×{meta['frame_shape'][1]};")
    elif h.get("method") == "events":
        prec = ", ".join(f"{a} {p:.2f}" for a, p in est["precision_per_action"].items())
        config_lines = [
            "flexstate's fold-event reader (what `flexstate train --preset static` serves where it wins out "
            "of fold, `flexstate.methods.events.events`): every frame at 64×64, the hand-free stills between folds, four "
            "numbers of the course (folds, where the largest comes, changes with no arm at the border, the "
            "largest undoing within a fold), 3 nearest neighbours; final decisions only.", "",
            f"Cross-validated on its training data (leave one out, what `flexstate info` reports): balanced "
            f"accuracy {est['loo_balanced_accuracy']:.2f}; the precision of an answer ({prec}) is the "
            "probability its decisions carry."]
        data_line = (f"- training: {meta['n_sequences']} sequences ({', '.join(f'{a} {n}' for a, n in meta['counts'].items())}), "
                     f"{meta['n_frames']} frames, every one, frames {meta['frame_shape'][0]}×{meta['frame_shape'][1]};")
    else:
        f = cfg["features"]
        rule = ("final decisions only" if meta.get("backoff") else
                f"early decision: posterior ≥ {cfg['decision']['threshold']} for "
                f"{cfg['decision']['k']} frames after {cfg['decision']['min_frames']}")
        config_lines = [
            f"The paper's method: stride {cfg['stride']}, M = {f['n_keypoints']}, {f['n_r']}×{f['n_theta']} bins, "
            f"K = {cfg['n_shapemes']}, Q = {cfg['n_components']}, R = {cfg['n_states']}, pseudo-count "
            f"{cfg['pseudo_count']}; {rule}."]
        if meta.get("backoff"):
            config_lines += ["", f"Trained as flexstate's method (the default), which backed off to this: {meta['backoff']} "
                             "(`flexstate.methods.flex.backoff`)."]
        contexts = f", {meta['n_shape_contexts']} shape contexts" if "n_shape_contexts" in meta else ""
        data_line = (f"- training: {meta['n_sequences']} sequences ({', '.join(f'{a} {n}' for a, n in meta['counts'].items())}), "
                     f"{meta['n_frames']} frames at stride {cfg['stride']}{contexts};")
    lines = [
        f"# `{name}` — shipped default model", "",
        f"Model id `{train['model_id']}`, method `{h.get('method', 'paper')}`, {model.stat().st_size // 1024} KiB, "
        f"format v{h['format_version']}, trained {meta.get('trained_at')}.", "",
        "## Data and command", "",
        "Simulated (`flexstate simulate`, see docs/simulators.md), several lab setups (one per seed) "
        "so the model is not tied to one camera and cloth; made by `bash bench/make_zoo.sh`:", "",
        data_line,
        f"- `flexstate train <train-data> -o {name}.flexmodel --preset {name}` ({train['seconds']:.0f} s).", "",
        "## Config", "", *config_lines, "",
        "## Measured accuracy", "",
        f"On {len(rows)} held-out sequences from lab setups the model never saw (other seeds):", "",
        "| | " + " | ".join(actions) + " | balanced |", "|---|" + "---|" * (len(actions) + 1),
        "| recall | " + " | ".join(f"{recall[a]:.2f}" for a in actions)
        + f" | {balanced:.2f} |", "",
        f"Early decision fired on {len(fired)} of {len(rows)}"
        + (f", right on {early_right} of those ({early_acc:.2f})." if fired else ".")
        + (f" {n_scene} in a scene unlike every training scene (`novel_scene`: no early decision, "
           "the final answer given)." if n_scene else "")
        + (f" {n_novel} unlike every training episode (final answer `unknown`)." if n_novel else ""), "",
        "The model is shipped so the daemon and the demo run out of the box; train on your own "
        "recordings for real decisions.", "",
    ]
    (model.with_suffix(".md")).write_text("\n".join(lines))
    print(f"wrote {model.with_suffix('.md')}")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
