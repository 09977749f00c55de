"""The gate on simulated dynamic episodes: does it refuse a refit on swapped labels, and let
an honest one through? (docs/learning.md, *The gate on simulated episodes*)

    flexstate simulate dynamic -o DATA --seed 11 --per-class success=32,failure=32
    python bench/learning_gate_sim.py DATA [--out bench/results/<today>/learning-gate-sim.json]

Per action, in file order: 12 episodes to train on (flexstate's method, the dynamic preset:
a 12 + 12 model), 6 told with the other action's label (swapped), 6 told honestly, the rest
held out. Each told episode is recorded as the daemon records it (the model's episode reader
at its stride); whether the model serving finds it suspect is what the daemon's learner
asks. For each case (swapped, honest): the refit of the model plus the 12 told outcomes, the
gate's verdict, and the held-out accuracy (final answers) of the model before, of the refit,
and of the model that would be served (the refit if the gate passed it, else the one before).
Also the refit's and the gate's seconds at 36 kept episodes, and the file's bytes per episode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _record(model: Any, frames: Any) -> dict[str, Any]:
    reader = model.new_episode(None, record=True)
    for lo in range(0, len(frames), 8):
        ev, missing = reader.evidence(frames[lo:lo + 8])
        for j in range(len(missing)):
            reader.step(None if missing[j] else ev[j], (lo + j) * model.stride)
    return reader.learning_data()


def _accuracy(model: Any, held: list[tuple[dict[str, Any], str]]) -> float:
    return round(sum(model.answer_recorded(d)[0] == lab for d, lab in held) / len(held), 4)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path)
    p.add_argument("--out", type=Path,
                   default=ROOT / "bench" / "results" / time.strftime("%Y-%m-%d", time.gmtime())
                   / "learning-gate-sim.json")
    args = p.parse_args()

    from flexstate.config import flex_preset
    from flexstate.io.data import read_frames
    from flexstate.io.persist import model_bytes
    from flexstate.learning import gate, is_suspect
    from flexstate.methods.flex.flexmethod import FlexMethodModel

    cfg = flex_preset("dynamic")
    actions = sorted(d.name for d in args.data.iterdir() if d.is_dir())
    files = {a: sorted((args.data / a).glob("*.avi")) for a in actions}
    other = {actions[0]: actions[1], actions[1]: actions[0]}
    t0 = time.perf_counter()
    train = [(read_frames(f, cfg.stride, whole=True), a) for a in actions for f in files[a][:12]]
    model = FlexMethodModel.fit([f for f, _ in train], [a for _, a in train], cfg, actions=actions)
    fit_s = time.perf_counter() - t0
    told = {a: [_record(model, read_frames(f, cfg.stride, whole=True)) for f in files[a][12:24]] for a in actions}
    held = [(_record(model, read_frames(f, cfg.stride, whole=True)), a) for a in actions for f in files[a][24:]]
    out: dict[str, Any] = {"data": str(args.data), "per_action": {a: len(files[a]) for a in actions},
                           "trained": len(train), "held_out": len(held), "fit_s": round(fit_s, 1),
                           "before": _accuracy(model, held)}
    for case in ("swapped", "honest"):
        learnt, suspects = model, 0
        for a in actions:
            block = told[a][:6] if case == "swapped" else told[a][6:12]
            for d in block:
                label = other[a] if case == "swapped" else a
                s, _, _ = is_suspect(model, d, label)
                suspects += s
                learnt = learnt.learn(d, label, suspect=s)
        t0 = time.perf_counter()
        cand = learnt.refit()
        refit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        v = gate(learnt, cand)
        gate_s = time.perf_counter() - t0
        served = cand if v.passed else model
        out[case] = {"suspect": suspects, "verdict": v.to_dict(), "refit_s": round(refit_s, 2),
                     "gate_s": round(gate_s, 2), "refit_held_out": _accuracy(cand, held),
                     "served_held_out": _accuracy(served, held)}
        print(case, out[case], flush=True)
    n_kept = len(learnt.training)
    size = len(model_bytes(learnt))
    out["file_bytes"] = size
    out["numbers_bytes_per_episode"] = round(learnt.training.nbytes / n_kept)
    out["kept_episodes"] = n_kept
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
