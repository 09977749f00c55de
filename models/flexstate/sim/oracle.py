"""A cheap oracle for the dynamic simulator: what does its hidden state say, and when?

Before asking a vision pipeline, ask the simulator's own hidden state. For each simulated
swing the lower rim's mean position relative to the jaw is tracked over the recorded window;
a linear read-out (logistic regression, balanced classes, repeated stratified k-fold) then
predicts the physics' label from

- ``last``: the rim's 3-D position (y, z) in one frame (by default the recording's last;
  ``end``), and
- ``course``: its positions over the ``course_ms`` before that frame, every ``step_ms``;
- per frame (``frame_scores``): the rim's (y, z) relative to the jaw in single frames.

Generator version 3 records past the grasp (near frame ``grasp_at`` = 216), so the command
line reports both questions: at the frame before the nominal grasp (is the outcome in the
rim's position there, or only in how it came?), and frame by frame over the recording
(early in the swing the state should say little, soon after the grasp nearly everything,
as a held rim stays at the jaw and a missed one flies on). Read-outs are also reported for
the swings whose rim arrived at the jaw only.

    python -m flexstate.sim.oracle -n 40 --seed 300
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from flexstate.sim.dynamic import GRASP_FRACTION, JAW_OFFSET, DynamicParams, simulate_physics

__all__ = ["RimTracks", "rim_tracks", "readout_accuracy", "oracle_scores", "frame_scores", "main"]

FRAMES = (100, 150, 180, 200, 215, 240, 264, 300, 383)   # default per-frame read-outs (384 frames)


@dataclass
class RimTracks:
    rim: np.ndarray          # (S, T, 3) mean lower rim minus jaw per recorded frame, m
    success: np.ndarray      # (S,) bool, the physics' label
    arrived: np.ndarray      # (S,) bool, the rim reached the jaw
    grasp_index: np.ndarray | None = None   # (S,) recording frame at which the jaw started to close


def rim_tracks(n: int, seed: int, n_frames: int = 384, **physics_options: object) -> RimTracks:
    """Simulate ``n`` swings of setup ``seed`` (physics only, as ``simulate_dataset`` draws
    them) and track the lower rim relative to the jaw."""
    rims, ok, arr, gi = [], [], [], []
    for k in range(n):
        p = DynamicParams.sample(np.random.default_rng([seed, k]), scene_seed=seed, n_frames=n_frames)
        res = simulate_physics(p, n_frames, **physics_options)   # type: ignore[arg-type]
        lower = res.positions[:, (res.ny - 1) * res.nx:].astype(np.float64)
        rims.append(lower.mean(axis=1) - (res.gripper + JAW_OFFSET))
        ok.append(res.outcome.success)
        arr.append(res.outcome.arrived)
        gi.append(res.outcome.grasp_index)
    return RimTracks(np.stack(rims), np.array(ok), np.array(arr), np.array(gi))


def readout_accuracy(X: np.ndarray, y: np.ndarray, *, C: float = 0.1, folds: int = 5,
                     shuffles: int = 5) -> float | None:
    """Mean balanced accuracy of a cross-validated linear read-out; None if a class has
    fewer members than ``folds``."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    y = np.asarray(y, bool)
    if min(int(y.sum()), int((~y).sum())) < folds:
        return None
    model = make_pipeline(StandardScaler(),
                          LogisticRegression(C=C, max_iter=3000, class_weight="balanced"))
    scores = []
    for s in range(shuffles):
        pred = cross_val_predict(model, X, y, cv=StratifiedKFold(folds, shuffle=True, random_state=s))
        scores.append(balanced_accuracy_score(y, pred))
    return float(np.mean(scores))


def oracle_scores(tracks: RimTracks, *, course_ms: int = 150, step_ms: int = 5,
                  end: int | None = None) -> dict[str, float | None]:
    """Balanced accuracy of the read-outs of frame ``end`` (default: the last) and of the
    course before it (all swings, and the arriving ones only)."""
    rim = tracks.rim[:, :, 1:]                          # y (towards the camera), z (up)
    e = rim.shape[1] - 1 if end is None else int(end)
    last = rim[:, e]
    course = rim[:, max(e - course_ms, 0):e:step_ms].reshape(len(rim), -1)
    a = tracks.arrived
    return {
        "last": readout_accuracy(last, tracks.success),
        "course": readout_accuracy(course, tracks.success),
        "last_arrived": readout_accuracy(last[a], tracks.success[a]),
        "course_arrived": readout_accuracy(course[a], tracks.success[a]),
    }


def frame_scores(tracks: RimTracks, frames: tuple[int, ...] = FRAMES) -> dict[int, float | None]:
    """Balanced accuracy of the read-out of the rim's (y, z) relative to the jaw in each
    single frame of ``frames`` (those inside the recording)."""
    rim = tracks.rim[:, :, 1:]
    return {int(t): readout_accuracy(rim[:, t], tracks.success) for t in frames if 0 <= t < rim.shape[1]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", type=int, default=40, help="swings per setup (default 40)")
    ap.add_argument("--seed", type=int, nargs="+", default=[300], help="setups (default 300)")
    args = ap.parse_args(argv)
    parts = [rim_tracks(args.n, s) for s in args.seed]
    tracks = RimTracks(np.concatenate([t.rim for t in parts]), np.concatenate([t.success for t in parts]),
                       np.concatenate([t.arrived for t in parts]),
                       np.concatenate([t.grasp_index for t in parts]))   # type: ignore[misc]
    gi = tracks.grasp_index
    assert gi is not None
    print(f"{len(tracks.success)} swings: {int(tracks.success.sum())} success, "
          f"{int((~tracks.arrived).sum())} did not arrive; the jaw started to close at frames "
          f"{int(gi.min())}-{int(gi.max())} (median {int(np.median(gi))})")

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    nominal = int(round(GRASP_FRACTION * tracks.rim.shape[1])) - 1
    print(f"at frame {nominal} (just before the nominal grasp) and the course before it:")
    for k, v in oracle_scores(tracks, end=nominal).items():
        print(f"  {k:15s} {fmt(v)}")
    print("single frames (the rim's y, z relative to the jaw):")
    for t, v in frame_scores(tracks).items():
        print(f"  frame {t:4d}      {fmt(v)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
