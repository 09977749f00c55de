"""Simulated datasets on disk: ``DIR/<action>/<sequence>.avi`` plus ``DIR/manifest.json``.

Sequence ``k`` of a run with seed ``S`` is drawn from ``numpy.random.default_rng([S, k])``
alone, so a dataset is the same for the same seed whatever else happens in the run, and a
per-class run is a subset of the plain run's sequences with the same seed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.errors import ConfigError, DatasetError
from flexstate.sim import dynamic, static
from flexstate.sim.writer import VIDEO_SUFFIX, pick_frames, write_contact_sheet, write_video

__all__ = ["SCENARIOS", "Scenario", "simulate_dataset", "parse_per_class"]

MANIFEST = "manifest.json"
PREVIEW = "preview.png"


@dataclass(frozen=True)
class Scenario:
    name: str
    generator: str           # module that generates it
    version: str             # bump when the same seed would give different frames
    actions: tuple[str, ...]
    fps: float
    default_frames: int | None   # None: each sequence draws its own length
    label_rule: str


SCENARIOS: dict[str, Scenario] = {
    "dynamic": Scenario(
        name="dynamic", generator="flexstate.sim.dynamic", version="3", actions=dynamic.ACTIONS,
        fps=dynamic.FPS, default_frames=384,
        label_rule="success iff outcome.arrived and outcome.rim_speed <= outcome.hold_speed: the jaw "
                   "closes when the lower rim comes within outcome.reach of its line and holds it only "
                   "if it arrives slowly enough (decided by the physics at the grasp; the recording is "
                   "locked to the robot's program, the grasp near frame params.grasp_at, exactly at "
                   "outcome.grasp_index, and runs on: a held rim follows the hand as it pulls down and "
                   "rests, a missed one flies on and falls freely)",
    ),
    "static": Scenario(
        name="static", generator="flexstate.sim.static", version="2", actions=static.ACTIONS,
        fps=static.FPS, default_frames=None,
        label_rule="the person's intent: bad_fold iff the fold routine was done with the "
                   "deviations listed in outcome.modes",
    ),
}


def parse_per_class(text: str, actions: tuple[str, ...]) -> dict[str, int]:
    """``"success=9,failure=18"`` -> ``{"success": 9, "failure": 18}``, validated."""
    out: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in actions:
            raise ConfigError(f"per-class {part!r}: expected ACTION=COUNT with ACTION one of {list(actions)}")
        try:
            count = int(value)
        except ValueError:
            raise ConfigError(f"per-class {part!r}: COUNT must be an integer") from None
        if count < 0:
            raise ConfigError(f"per-class {part!r}: COUNT must be >= 0")
        out[name] = count
    if not out or sum(out.values()) == 0:
        raise ConfigError(f"per-class {text!r}: ask for at least one sequence")
    return out


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise DatasetError(f"{out_dir}: exists and is not a directory")
        if any(out_dir.iterdir()):
            raise DatasetError(f"{out_dir}: directory is not empty; choose a new output directory")
    out_dir.mkdir(parents=True, exist_ok=True)


def simulate_dataset(
    scenario: str,
    out_dir: str | Path,
    *,
    n: int | None = None,
    per_class: Mapping[str, int] | None = None,
    seed: int = 0,
    n_frames: int | None = None,
    preview: bool = False,
    progress: bool = False,
    max_tries: int | None = None,
) -> dict[str, Any]:
    """Simulate a dataset and write it to ``out_dir`` (which must be new or empty).

    Give ``n`` (that many sequences; dynamic labels as the physics decides them, static
    labels alternating) or ``per_class`` (``{action: count}``; the dynamic scenario keeps
    simulating, at most ``max_tries`` sequences, until each class has its count and drops
    the surplus before rendering). ``n_frames`` overrides the dynamic sequence length
    (default 384) or fixes the static one (default 400-600 drawn per sequence).

    Returns the manifest (also written to ``out_dir/manifest.json``).
    """
    if scenario not in SCENARIOS:
        raise ConfigError(f"scenario={scenario!r}: choose one of {sorted(SCENARIOS)}")
    sc = SCENARIOS[scenario]
    if (n is None) == (per_class is None):
        raise ConfigError("give exactly one of n (a number of sequences) or per_class ({action: count})")
    if n is not None and n < 1:
        raise ConfigError(f"n={n}: need at least one sequence")
    want: dict[str, int] | None = None
    if per_class is not None:
        unknown = set(per_class) - set(sc.actions)
        if unknown or any(v < 0 for v in per_class.values()) or sum(per_class.values()) == 0:
            raise ConfigError(f"per_class={dict(per_class)!r}: counts >= 0 for actions {list(sc.actions)}, "
                              "at least one > 0")
        want = {a: int(per_class.get(a, 0)) for a in sc.actions}
    if n_frames is not None and n_frames < 1:
        raise ConfigError(f"n_frames={n_frames}: need at least one frame")
    if seed < 0:
        raise ConfigError(f"seed={seed}: must be >= 0")
    out_dir = Path(out_dir)
    _check_out_dir(out_dir)

    total = n if want is None else sum(want.values())
    if max_tries is None:
        max_tries = max(50, 12 * total)
    counts = {a: 0 for a in sc.actions}
    sequences: list[dict[str, Any]] = []
    sheet_rows: list[tuple[str, np.ndarray, np.ndarray]] = []
    discarded = 0
    tries = 0

    from tqdm import tqdm

    bar = tqdm(total=total, desc=f"simulate {scenario}", unit="seq", disable=not progress)
    try:
        index = 0
        while len(sequences) < total:
            if tries >= max_tries:
                raise DatasetError(
                    f"{scenario}: after {tries} simulated sequences the classes have {counts}, "
                    f"wanted {want}; ask for fewer of the rare class or raise max_tries")
            rng = np.random.default_rng([seed, index])
            render_rng = np.random.default_rng([seed, index, 1])
            tries += 1
            if scenario == "dynamic":
                length = n_frames or sc.default_frames
                params = dynamic.DynamicParams.sample(rng, scene_seed=seed, n_frames=length)
                physics = dynamic.simulate_physics(params, length)
                label = physics.outcome.label
                if want is not None and counts[label] >= want[label]:
                    discarded += 1
                    index += 1
                    continue
                frames = dynamic.render_frames(params, physics, render_rng)
                outcome = physics.outcome.to_dict()
                param_dict = params.to_dict()
            else:
                if want is not None:
                    label = next(a for a in sc.actions if counts[a] < want[a])
                else:
                    label = sc.actions[index % 2]
                params = static.StaticParams.sample(rng, label, scene_seed=seed)
                if n_frames is not None:
                    params = static.StaticParams.from_dict({**params.to_dict(), "n_frames": n_frames,
                                                            "durations": _rescale(params, n_frames)})
                frames, outcome = static.simulate_sequence(params, render_rng)
                param_dict = params.to_dict()
            name = f"{scenario}_{index:04d}"
            rel = Path(label) / f"{name}{VIDEO_SUFFIX}"
            write_video(out_dir / rel, frames, sc.fps)
            counts[label] += 1
            sequences.append({
                "path": rel.as_posix(), "name": name, "action": label, "label": label, "index": index,
                "frames": int(len(frames)), "fps": sc.fps, "frame_shape": list(frames.shape[1:]),
                "params": _jsonable(param_dict), "outcome": _jsonable(outcome),
            })
            if preview and sum(1 for row in sheet_rows if row[0].startswith(label + " ")) < 3:
                picks = (_dynamic_picks(len(frames), physics.outcome.grasp_index) if scenario == "dynamic"
                         else pick_frames(len(frames)))
                caption = f"{label} {name}"
                if scenario == "dynamic":
                    caption += (f"  rim {outcome['rim_speed']:.1f} m/s (holds {outcome['hold_speed']:.1f})"
                                if outcome["arrived"] else "  rim did not arrive")
                else:
                    caption += f"  {', '.join(outcome['modes']) or 'no deviation'}"
                sheet_rows.append((caption, frames[picks], picks))
            bar.update(1)
            bar.set_postfix(counts)
            index += 1
    finally:
        bar.close()

    manifest: dict[str, Any] = {
        "generator": sc.generator,
        "version": sc.version,
        "flexstate_version": _flexstate_version(),
        "scenario": scenario,
        "seed": seed,
        "fps": sc.fps,
        "actions": list(sc.actions),
        "label_rule": sc.label_rule,
        "requested": {"n": n} if want is None else {"per_class": want},
        "counts": counts,
        "simulated": tries,
        "discarded": discarded,
        "sequences": sequences,
    }
    with open(out_dir / MANIFEST, "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=1)
    if preview:
        sheet_rows.sort(key=lambda row: sc.actions.index(row[0].split(" ")[0]))
        write_contact_sheet(out_dir / PREVIEW, sheet_rows)
    return manifest


def _dynamic_picks(n_frames: int, grasp: int) -> np.ndarray:
    """Preview columns of a dynamic sequence: the swing, the grasp and what follows it (at
    384 frames and the grasp at 216, the frames of the dev set's preview)."""
    if n_frames < 10:
        return pick_frames(n_frames)
    k = n_frames / 384.0
    picks = [0, 60 * k, 120 * k, 170 * k, 200 * k, grasp, grasp + 24, grasp + 48, grasp + 104, n_frames - 1]
    return np.clip(np.round(picks).astype(int), 0, n_frames - 1)


def _rescale(params: static.StaticParams, n_frames: int) -> list[int]:
    """Static durations squeezed or stretched to a fixed sequence length."""
    d = np.array(params.durations, dtype=float)
    budget = max(n_frames - params.start_idle, len(d))
    return [int(v) for v in np.maximum(np.floor(d * budget * 0.9 / d.sum()), 1)]


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _flexstate_version() -> str:
    from flexstate import __version__

    return __version__
