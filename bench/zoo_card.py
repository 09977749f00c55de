"""Write the card of a shipped model: python bench/zoo_card.py NAME WORKDIR (see make_zoo.sh)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from flexstate.persist import read_header

ROOT = Path(__file__).resolve().parents[1]


def main(name: str, work: Path) -> None:
    model = ROOT / "models" / "flexstate" / "zoo" / f"{name}.flexmodel"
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
    f = cfg["features"]
    balanced = sum(recall.values()) / len(actions)
    lines = [
        f"# `{name}` — shipped default model", "",
        f"Model id `{train['model_id']}`, {model.stat().st_size // 1024} KiB, format v{h['format_version']}, "
        f"trained {meta.get('trained_at')}.", "",
        "## Data and command", "",
        "Simulated (`flexstate simulate`, see docs/simulators.md), several lab setups (one per seed) "
        "so the model is not tied to one camera and cloth; made by `bash bench/make_zoo.sh`:", "",
        f"- training: {meta['n_sequences']} sequences ({', '.join(f'{a} {n}' for a, n in meta['counts'].items())}), "
        f"{meta['n_frames']} frames at stride {cfg['stride']}, {meta['n_shape_contexts']} shape contexts, "
        f"frames {meta['frame_shape'][0]}×{meta['frame_shape'][1]};",
        f"- `flexstate train <train-data> -o {name}.flexmodel --preset {name}` ({train['seconds']:.0f} s).", "",
        "## Config", "",
        f"stride {cfg['stride']}, M = {f['n_keypoints']}, {f['n_r']}×{f['n_theta']} bins, K = {cfg['n_shapemes']}, "
        f"Q = {cfg['n_components']}, R = {cfg['n_states']}, pseudo-count {cfg['pseudo_count']}, Canny without "
        f"hysteresis (threshold {f['canny_high']}); early decision: posterior ≥ {cfg['decision']['threshold']} for "
        f"{cfg['decision']['k']} frames after {cfg['decision']['min_frames']}.", "",
        "## Measured accuracy", "",
        f"On {len(rows)} held-out sequences from lab setups the model never saw (other seeds):", "",
        "| | " + " | ".join(actions) + " | balanced |", "|---|" + "---|" * (len(actions) + 1),
        "| recall | " + " | ".join(f"{recall[a]:.2f}" for a in actions)
        + f" | {balanced:.2f} |", "",
        f"Early decision fired on {len(fired)} of {len(rows)}"
        + (f", right on {early_acc:.2f} of those." if fired else "."), "",
        f"Training-set accuracy (optimistic): {train['train_accuracy']:.2f}. "
        + ("That is close to chance: on the simulated data the method does not separate the classes "
           "well (docs/results.md says how far and why). " if balanced < 0.65 else "")
        + "The model is shipped so the daemon and the demo run out of the box; train on your own "
        "recordings for real decisions.", "",
    ]
    (model.with_suffix(".md")).write_text("\n".join(lines))
    print(f"wrote {model.with_suffix('.md')}")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
