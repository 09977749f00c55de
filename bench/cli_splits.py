#!/usr/bin/env python3
"""The hidden test sets' CLI protocol (``cli_eval.py``, the team's evaluation
script; it and the independent dev sets under ``DEVSETS`` are not in this
repository) in-process, over many split seeds: the same halvings (``random.Random(seed)``
over each action's sorted videos, the first half trains), flexstate's method fitted on the
training half (``FlexMethodModel.fit_from_numbers``, what ``flexstate train`` fits; the
back-off is only counted, not fitted), every test video read online through
``FlexEpisode.step``. Silhouette numbers are computed once per video (both polarities), so
20 seeds take about a minute where the CLI takes twenty. The training videos are in
``train``'s order (its folds); the videos are decoded here with ``read_frames`` as ``train``
and ``classify`` do.

    python bench/cli_splits.py DEVSETS/dynamic-mujoco --preset dynamic --seeds 20
    python bench/cli_splits.py DATA --preset dynamic --lags 4     # another FlexConfig.lags

Prints one JSON line per seed and a summary: final balanced accuracy (mean, lowest), pooled
early precision, share decided early, balanced share decided right by the deadline (dynamic:
source frame 264; static: 75 % of the sequence), splits that would back off.
"""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path

import numpy as np

from flexstate.config import flex_preset
from flexstate.io.data import read_frames
from flexstate.methods.flex.backoff import carries_nothing
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.flex.readout import velocity_features
from flexstate.methods.flex.silhouette import POLARITIES, sequence_silhouettes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="DATA/<action>/<video>")
    ap.add_argument("--preset", choices=["dynamic", "static"], required=True)
    ap.add_argument("--seeds", type=int, default=20, help="split seeds 1..N (default 20)")
    ap.add_argument("--lags", type=int, nargs="+", default=None, help="FlexConfig.lags (default: the preset's)")
    ap.add_argument("--only", type=int, nargs="+", default=None, help="only these split seeds")
    a = ap.parse_args()
    cfg = flex_preset(a.preset)
    if a.lags:
        cfg = cfg.replace(lags=tuple(a.lags))
    root = Path(a.data)
    actions = tuple(sorted(p.name for p in root.iterdir() if p.is_dir()))
    files = {act: sorted(p for p in (root / act).iterdir() if p.suffix in (".avi", ".mp4", ".mkv")) for act in actions}
    raw = {f: {p: sequence_silhouettes(read_frames(f, cfg.stride), p, cfg.mask_threshold) for p in POLARITIES}
           for fs in files.values() for f in fs}
    runs = []
    for seed in a.only or range(1, a.seeds + 1):
        rng = random.Random(seed)
        train, test = [], []
        for act in actions:
            fs = list(files[act])
            rng.shuffle(fs)
            k = len(fs) // 2
            train += [(f, act) for f in sorted(fs[:k])]     # in train's order: its folds
            test += [(f, act) for f in fs[k:]]
        y = np.array([actions.index(act) for _, act in train])
        numbers = {p: [velocity_features(raw[f][p], cfg.lags) for f, _ in train] for p in POLARITIES}
        model = FlexMethodModel.fit_from_numbers(numbers, y, cfg, actions=actions)
        hit, n, by = np.zeros(len(actions)), np.zeros(len(actions)), np.zeros(len(actions))
        fired = right = 0
        for f, act in test:
            sil = raw[f][model.polarity]
            ep = model.new_episode()
            for t, row in enumerate(sil):
                ep.step(row, t * cfg.stride)
            c = actions.index(act)
            n[c] += 1
            hit[c] += ep.final(len(sil) * cfg.stride).decision.action == act
            if ep.decision is not None:
                fired += 1
                right += ep.decision.action == act
                limit = 264 if a.preset == "dynamic" else 0.75 * len(sil) * cfg.stride
                by[c] += ep.decision.action == act and ep.decision.frame <= limit
        run = {"seed": seed, "balanced_accuracy": round(float((hit / n).mean()), 4), "decided": fired,
               "right": right, "right_by_deadline_balanced": round(float((by / n).mean()), 4),
               "backoff": carries_nothing(model), "n_test": len(test), "polarity": model.polarity,
               "rule": [model.rule.threshold, model.rule.min_frames * cfg.stride]}
        runs.append(run)
        print(json.dumps(run), flush=True)
    fired = sum(r["decided"] for r in runs)
    print(json.dumps({"seeds": len(runs), "lags": list(cfg.lags),
                      "balanced_accuracy": round(float(np.mean([r["balanced_accuracy"] for r in runs])), 3),
                      "lowest": min(r["balanced_accuracy"] for r in runs),
                      "early_precision": round(sum(r["right"] for r in runs) / max(fired, 1), 3),
                      "decided": round(fired / sum(r["n_test"] for r in runs), 3),
                      "right_by_deadline": round(float(np.mean([r["right_by_deadline_balanced"] for r in runs])), 3),
                      "backoff_splits": sum(r["backoff"] for r in runs)}))


if __name__ == "__main__":
    main()
