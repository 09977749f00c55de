#!/usr/bin/env python3
"""Does the static simulator's scene carry the label, and in what form?

The static label is the person's routine: a bad fold is done in a wrong course (``incomplete``,
``order``, ``redo``; docs/simulators.md), at the person's own pace (each fold 1-2.3 s, the
sequence 400-600 frames). This reads the label three ways off one written data set (its
manifest holds every sequence's parameters, so the hidden state is replayed exactly):

- **hidden state, aligned in time**: per frame the shirt's footprint in its own frame (width,
  length), its highest and mean point, whether hands are in view; read at the last frame, at
  20 or 10 time-normalised samples, and at fixed frames since the start (as an online
  per-time reader sees them);
- **hidden state, course events** (invariant to the pace): how many times the cloth is lifted
  (its top more than 3 cm above the start), how many lifts changed nothing (dropped back),
  where among the others the fold that shortens the shirt most comes (the top fold: last in
  a correct routine), and how much the cloth moves while no hand is in view (a raised flap
  pressed flat later);
- **the camera**: flexstate's 16 silhouette numbers of the video frames (stride 5, the
  preset's polarity pair), read like the first.

Each read-out is a logistic regression on standardised inputs, C = 0.1, balanced accuracy over
5-fold x 5 shuffles.

    python bench/static_oracle.py DATA        # DATA written by `flexstate simulate static`
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import balanced_accuracy_score
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from flexstate.config import flex_preset
from flexstate.io.data import read_frames
from flexstate.methods.flex.silhouette import sequence_silhouettes
from flexstate.sim.static import FoldTimeline, StaticParams, _pose, fold_program, make_shirt


def hidden_track(params: dict) -> np.ndarray:
    """(T, 5): width, length (shirt frame, m), highest and mean z (m), hands in view (0/1)."""
    p = StaticParams.from_dict(params)
    rot, shift = _pose(p)
    out = []
    for x, hands in FoldTimeline(p, make_shirt(p), fold_program(p)).frames():
        xy = (x[:, :2] - shift) @ rot
        out.append([np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), x[:, 2].max(), x[:, 2].mean(), hands is not None])
    return np.array(out, float)


def course_events(h: np.ndarray) -> list[float]:
    w, length, zmax, zmean, hands = h.T
    up = zmax > zmax[0] + 0.03
    segs, start = [], None
    for t in range(len(up)):
        if up[t] and start is None:
            start = t
        if start is not None and (not up[t] or t == len(up) - 1):
            segs.append((start, t))
            start = None
    dw = np.array([w[min(b + 3, len(h) - 1)] - w[max(a - 3, 0)] for a, b in segs])
    dl = np.array([length[min(b + 3, len(h) - 1)] - length[max(a - 3, 0)] for a, b in segs])
    null = (np.abs(dw) < 0.01) & (np.abs(dl) < 0.01)
    eff = np.flatnonzero(~null)
    top = eff[np.argmin(dl[eff])] if len(eff) else 0
    place = float(np.searchsorted(eff, top)) / max(len(eff) - 1, 1)
    alone = (hands[1:] == 0) & (hands[:-1] == 0)
    moved = float(np.abs(np.diff(zmean))[alone].sum())
    return [len(segs), int(null.sum()), place, moved]


def score(F: np.ndarray, y: np.ndarray, reps: int = 5) -> float:
    accs = []
    for r in range(reps):
        cv = StratifiedKFold(5, shuffle=True, random_state=r)
        pred = cross_val_predict(make_pipeline(StandardScaler(), LogisticRegression(C=0.1, max_iter=2000)),
                                 F, y, cv=cv)
        accs.append(balanced_accuracy_score(y, pred))
    return round(float(np.mean(accs)), 2)


def aligned_readers(X: list[np.ndarray], y: np.ndarray) -> dict[str, float]:
    def course(n: int) -> np.ndarray:
        return np.stack([np.concatenate([np.interp(np.linspace(0, len(x) - 1, n), np.arange(len(x)), x[:, j])
                                         for j in range(x.shape[1])]) for x in X])
    shortest = min(len(x) for x in X)
    out = {"last": score(np.stack([x[-1] for x in X]), y), "course 20": score(course(20), y),
           "course 10": score(course(10), y)}
    for f in (0.25, 0.5, 0.75, 1.0):
        out[f"frame {int(f * shortest) - 1}"] = score(np.stack([x[int(f * shortest) - 1] for x in X]), y)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path)
    a = ap.parse_args()
    m = json.loads((a.data / "manifest.json").read_text())
    seqs = sorted(m["sequences"], key=lambda s: s["path"])
    y = np.array([s["label"] == "good_fold" for s in seqs], int)
    H = [hidden_track(s["params"]) for s in seqs]
    E = np.array([course_events(h) for h in H])
    cfg = flex_preset("static")
    cams = {}
    for pol in ("bright", "dark"):
        cams[pol] = [sequence_silhouettes(read_frames(a.data / s["path"], cfg.stride), pol, cfg.mask_threshold)
                     for s in seqs]
    modes = [", ".join(s["outcome"]["modes"]) or "good" for s in seqs]
    res = {"data": str(a.data), "n": len(y), "generator_version": m.get("version"),
           "hidden, aligned": aligned_readers([h[::cfg.stride] for h in H], y),
           "hidden, course events": score(E, y),
           "events per mode (lifts, null lifts, place of the top fold, motion without hands)":
               {mo: np.round(E[[i for i, x in enumerate(modes) if x == mo]].mean(0), 2).tolist()
                for mo in sorted(set(modes))},
           **{f"camera silhouettes ({pol}), aligned": aligned_readers(cams[pol], y) for pol in cams}}
    for k, v in res.items():
        print(f"{k}: {json.dumps(v)}")


if __name__ == "__main__":
    main()
