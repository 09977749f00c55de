"""The learning curve of on-line learning, one command:

    python bench/learning_curve.py [--sim DIR] [--dev DIR] [--out docs/results/learning]

``--dev DIR``: an independent dynamic data set (``DIR/<action>/<video>``; none is in this
repository); without it the ``dev`` and ``new`` runs are skipped.

For each data set: a model trained on 2 + 2 episodes (flexstate's method, the dynamic preset)
is served by a real daemon (``flexstate serve --learn --refit-every 10``, a subprocess on a
loopback Zenoh endpoint); the rest of the data set, in a seeded random order, is replayed to it
over Zenoh at 1 kHz one sequence at a time with ``--feedback`` (the replay client's ``replay``
with ``feedback=True``), as a robot cell would: a fold, its outcome, the next fold once the
daemon has taken the outcome in (its learner idle: a refit, which runs in the background,
finished). Each episode's decision is the daemon's, made by the model it had learnt from
the episodes before it. Beside it, offline: ``FlexMethodModel.fit`` (what ``flexstate train``
runs) on the same first n episodes at every n where the daemon's served model changed (a
refit swapped in), scoring the same next episodes. Plotted: final-decision accuracy over blocks of 10 episodes against the number
of episodes seen.

The new-action case (on the dev set): the same start (2 success + 2 failure), then a third
action first shown on-line, ``reverse`` (a dev-set sequence played backwards: the same cloth
and camera, another motion), every third episode. The daemon learns a new action only when
``--learn-actions`` names it (by default an outcome may carry only the model's own actions),
so this run serves with ``--learn-actions`` set to the model's actions plus ``reverse``.
Written: ``OUT/results.json``, ``OUT/learning_curve.png`` and ``OUT/learning-curve.md`` (the
section docs/results.md links; replaced on every run).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REFIT_EVERY = 10
BLOCK = 10
LIMIT = 0          # --limit: at most this many episodes a run (a smoke test)


def order(ds, seed: int) -> list:
    """2 + 2 first (the initial training set), then every other sequence, seeded shuffle."""
    rng = np.random.default_rng(seed)
    seqs = list(ds.sequences)
    rng.shuffle(seqs)
    first = [s for a in ds.actions[:2] for s in [x for x in seqs if x.action == a][:2]]
    return first + [s for s in seqs if s not in first]


def start_daemon(model: Path, tmp: Path, refit_every: int,
                 learn_actions: list[str] | None = None) -> tuple[subprocess.Popen, str, str, Path]:
    """``learn_actions``: the labels an outcome may carry (``--learn-actions``); None: the
    daemon's default, the model's own actions."""
    from flexstate_clients._daemon_proc import DaemonProcess
    from flexstate_clients.zenoh_args import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    prefix = f"lc{uuid.uuid4().hex[:6]}"
    log = tmp / f"daemon-{prefix}.log"
    args = ["--model", str(model), "--learn", "--refit-every", str(refit_every), "--listen", endpoint,
            "--prefix", prefix, "--preview-hz", "0"]
    if learn_actions:
        args += ["--learn-actions", ",".join(learn_actions)]
    proc = DaemonProcess(args, log).proc
    return proc, endpoint, prefix, log


def wait_status(session, keys, pred, timeout: float) -> dict[str, Any]:
    from flexstate_clients import wire

    t_end = time.monotonic() + timeout
    st: dict[str, Any] = {}
    while time.monotonic() < t_end:
        for r in session.get(keys.status, timeout=2.0):
            if r.ok is not None:
                st = wire.check_status(r.ok.payload.to_bytes())
        if st and pred(st):
            return st
        time.sleep(0.05)
    raise TimeoutError(f"daemon status never matched; last: {st.get('learning')}")


def daemon_run(model: Path, episodes: list[tuple[str, str | None, str]], tmp: Path, load,
               learn_actions: list[str] | None = None) -> list[dict]:
    """Serve ``model`` with --learn (and ``--learn-actions``, if given), replay ``episodes``
    [(path, label, name)] one by one with feedback; per episode: label, final and first
    decision, the model that scored it."""
    import zenoh

    from flexstate_clients import wire
    from flexstate_clients._daemon_proc import stop_process
    from flexstate_clients.replay import ReplayOptions, ReplaySequence, replay
    from flexstate_clients.zenoh_args import zenoh_config

    proc, endpoint, prefix, log = start_daemon(model, tmp, REFIT_EVERY, learn_actions)
    keys = wire.Keys(prefix, "cam0")
    out = []
    try:
        with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as s:
            wait_status(s, keys, lambda st: True, 60)
            opts = ReplayOptions(rate=1000, feedback=True, settle=10, connect_timeout=30)
            for i, (path, label, name) in enumerate(episodes):
                before = wait_status(s, keys, lambda st: True, 30)
                rep = replay(s, keys, [ReplaySequence(path, label, name)], opts, load=load)
                seq = rep["sequences"][0]
                st = wait_status(s, keys, lambda st, i=i: st["learning"]["learnt"] + st["learning"]["rejected"]
                                 >= i + 1 and st["learning"]["idle"], 300)
                out.append({"name": name, "label": label, "final": seq["final_decision"],
                            "first": seq["decision"], "first_kind": seq["decision_kind"],
                            "model_id": seq["model_id"] or before["model_id"], "rejected": rep["rejected"],
                            "fitted_on": sum(before["learning"]["training_episodes"][a]
                                                                             for a in before["actions"]),
                            "refits": st["learning"]["refits"], "last_refit_s": st["learning"]["last_refit_s"],
                            "refits_refused": st["learning"].get("refits_refused", 0),
                            "rejected_reasons": st["learning"]["rejected_reasons"],
                            "latency_p99_ms": rep["latency_ms"]["p99"], "dropped": rep["dropped"],
                            "accounted": rep["accounted"]})
                print(f"  {i + 1:3d} {name:28s} {label:9s} final={seq['final_decision']} "
                      f"refits={st['learning']['refits']}", flush=True)
    finally:
        stop_process(proc, timeout=30)
    out_log = log.read_text(errors="replace")
    refit_s = [float(m) for m in re.findall(r"event=refitted .*?seconds=([0-9.]+)", out_log)]
    for r in out:
        r["refit_seconds_all"] = refit_s
    return out


def offline_curve(seqs: list, frames: dict[str, np.ndarray], cfg, points: list[int], labels: list[str]) -> dict:
    """FlexMethodModel.fit on the first n episodes at each n of ``points``; each model scores
    the episodes up to the next point (the ones the daemon scored with its model of n)."""
    from flexstate.methods.flex.flexmethod import FlexMethodModel

    right: dict[int, bool] = {}
    for j, n in enumerate(points):
        train = [s for s in seqs[:n]]
        acts = tuple(dict.fromkeys(labels[:n]))
        ok = [a for a in acts if labels[:n].count(a) >= 2]
        keep = [i for i in range(n) if labels[i] in ok]
        model = FlexMethodModel.fit([frames[train[i]] for i in keep], [labels[i] for i in keep], cfg,
                                    actions=tuple(ok), meta={"frame_shape": [256, 256]})
        hi = points[j + 1] if j + 1 < len(points) else len(seqs)
        for i in range(n, hi):
            right[i] = model.classify_frames(frames[seqs[i]]).action == labels[i]
    return right


def blocks(values: list[tuple[int, bool]], size: int = BLOCK) -> list[tuple[int, float, int]]:
    """(episodes seen at the block's start, accuracy, n) per block of ``size`` episodes."""
    out = []
    for lo in range(0, len(values), size):
        part = values[lo:lo + size]
        out.append((part[0][0], float(np.mean([v for _, v in part])), len(part)))
    return out


def curve(name: str, ds_root: Path, tmp: Path, seed: int, new_action: bool = False) -> dict[str, Any]:
    from flexstate.config import flex_preset
    from flexstate.io.data import find_dataset, read_frames
    from flexstate.io.persist import save_model
    from flexstate.methods.flex.flexmethod import FlexMethodModel

    ds = find_dataset(ds_root)
    cfg = flex_preset("dynamic")
    seqs = order(ds, seed)
    plan = [(str(s.path), s.action, f"{s.action}/{s.name}") for s in seqs]
    if new_action:
        # every third episode after the first 8: a sequence played backwards, label "reverse"
        rest = plan[4:]
        rev = [(p + "#reverse", "reverse", n + "-reversed") for p, _, n in rest[1::3]]
        mixed = []
        for i, item in enumerate(rest):
            mixed.append(item)
            if i >= 4 and i % 3 == 1 and rev:
                mixed.append(rev.pop(0))
        plan = plan[:4] + mixed[:40]
    if LIMIT:
        plan = plan[:LIMIT]

    def load(path: str, stride: int = 1) -> np.ndarray:
        if path.endswith("#reverse"):
            return np.ascontiguousarray(read_frames(path[: -len("#reverse")], stride)[::-1])
        return read_frames(path, stride)

    t0 = time.time()
    strided = {p: load(p, cfg.stride) for p, _, _ in plan}
    labels = [lab for _, lab, _ in plan]
    m0 = FlexMethodModel.fit([strided[p] for p, _, _ in plan[:4]], labels[:4], cfg,
                             meta={"frame_shape": [256, 256], "n_sequences": 4})
    m0_path = tmp / f"{name}-2+2.flexmodel"
    save_model(m0, m0_path)
    print(f"{name}: {len(plan)} episodes, initial model {m0.model_id} on 2 + 2", flush=True)
    # A new action is learnt only when --learn-actions names it (the default: the model's own).
    learn_actions = [*m0.actions, "reverse"] if new_action else None
    daemon = daemon_run(m0_path, plan[4:], tmp, load, learn_actions)
    # The offline models where the daemon's served model changed (a refit swapped in: the
    # episodes before it were all learnt, the runs wait for the learner), and at the start.
    points = [4] + [4 + i for i in range(1, len(daemon)) if daemon[i]["model_id"] != daemon[i - 1]["model_id"]]
    offline = offline_curve([p for p, _, _ in plan], strided, cfg, points, labels)
    per = [{**d, "offline_right": offline.get(4 + i)} for i, d in enumerate(daemon)]
    seen = list(range(4, 4 + len(per)))
    res = {
        "data": str(ds_root), "episodes": len(plan), "order_seed": seed, "refit_every": REFIT_EVERY,
        "learn_actions": learn_actions,
        "per_episode": per,
        "daemon_blocks": blocks([(n, d["final"] == d["label"]) for n, d in zip(seen, per, strict=True)]),
        "offline_blocks": blocks([(n, bool(d["offline_right"])) for n, d in zip(seen, per, strict=True)]),
        "daemon_accuracy": float(np.mean([d["final"] == d["label"] for d in per])),
        "offline_accuracy": float(np.mean([bool(d["offline_right"]) for d in per])),
        "seconds": round(time.time() - t0, 1),
    }
    if new_action:
        rev_eps = [(n, d) for n, d in zip(seen, per, strict=True) if d["label"] == "reverse"]
        res["reverse"] = [{"seen": n, "told_before": k, "final": d["final"], "right": d["final"] == "reverse"}
                          for k, (n, d) in enumerate(rev_eps)]
    return res


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [k for k in results if not k.startswith("_")]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        r = results[name]
        for key, lab, style in (("daemon_blocks", "daemon, learning on-line", "o-"),
                                ("offline_blocks", "offline fit on the same first n", "s--")):
            b = r[key]
            ax.plot([x[0] + x[2] / 2 for x in b], [x[1] for x in b], style, label=lab)
        if "reverse" in r:
            ax.plot([x["seen"] for x in r["reverse"]], [1.0 if x["right"] else 0.0 for x in r["reverse"]],
                    "x", color="k", label="'reverse' episodes (new action)")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("episodes seen")
        ax.set_ylabel(f"final decisions right (blocks of {BLOCK})")
        ax.set_title(name)
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_section(results: dict[str, Any], out: Path) -> None:
    lines = ["<!-- written by bench/learning_curve.py on every run: edit the script, not this file -->",
             "# On-line learning: the learning curve", "",
             "`python bench/learning_curve.py` (" + results["_meta"]["when"] + f", {results['_meta']['seconds']} s). "
             "A daemon serving flexstate's method trained on 2 + 2 episodes learns from the outcome "
             f"of every further episode (`serve --learn --refit-every {REFIT_EVERY}`, `replay --feedback`, "
             "one episode at a time at 1 kHz, the next once the outcome is taken in); each episode is "
             "decided by the model learnt from the episodes before it. Offline: `FlexMethodModel.fit` "
             "on the same first n episodes wherever the daemon's served model changed (a refit swapped in), on the same next "
             f"episodes. Final decisions right, per block of {BLOCK} episodes:", "",
             "![learning curve](learning_curve.png)", ""]
    for name in [k for k in results if not k.startswith("_")]:
        r = results[name]
        lines.append(f"**{name}** (`{r['data']}`, {r['episodes']} episodes, order seed {r['order_seed']}): "
                     f"daemon {r['daemon_accuracy']:.2f}, offline {r['offline_accuracy']:.2f} over episodes 5-"
                     f"{4 + len(r['per_episode'])}.")
        lines.append("")
        lines.append("| episodes seen | daemon | offline | n |")
        lines.append("|---|---|---|---|")
        for (s0, a, n), (_, b, _) in zip(r["daemon_blocks"], r["offline_blocks"], strict=True):
            lines.append(f"| {s0}-{s0 + n - 1} | {a:.2f} | {b:.2f} | {n} |")
        lines.append("")
        refit_s = r["per_episode"][-1]["refit_seconds_all"] if r["per_episode"] else []
        refused = r["per_episode"][-1].get("refits_refused", 0) if r["per_episode"] else 0
        if refused:
            lines.append(f"Refits the gate refused (never served): {refused}.")
            lines.append("")
        if refit_s:
            lines.append(f"Refits served: {len(refit_s)}, {min(refit_s):.1f}-{max(refit_s):.1f} s each "
                         "(a spawned process at nice 19, the import included); the replay's capture->belief "
                         f"p99 per episode at most {max(d['latency_p99_ms'] or 0 for d in r['per_episode']):.1f} ms, "
                         f"frames dropped {sum(d['dropped'] for d in r['per_episode'])}, every frame accounted: "
                         f"{all(d['accounted'] for d in r['per_episode'])}; frames counted outside their episode "
                         f"(a start that reached the daemon more than 50 ms after the first frames: the episode "
                         f"is scored and learnt without them) "
                         f"{sum(d.get('rejected', 0) for d in r['per_episode'])} in "
                         f"{sum(1 for d in r['per_episode'] if d.get('rejected'))} episodes.")
            lines.append("")
        if "reverse" in r:
            rv = r["reverse"]
            lines.append("New action `reverse` (first shown on-line; the daemon serves with `--learn-actions` "
                         "naming it beside the model's actions): its episodes, in order, decided "
                         + ", ".join(f"{x['final']}" for x in rv)
                         + f" ({sum(x['right'] for x in rv)} of {len(rv)} right; the first two cannot be: flex "
                         "holds a new action until its second episode, then refits; the refit is served only "
                         "if the gate passes it).")
            lines.append("")
    # Its own file beside the run's results (docs/results.md, written by hand, links it).
    (out / "learning-curve.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim", type=Path, default=None,
                    help="a flexstate dynamic simulated data set (default: simulate 16 + 16 into the temp folder)")
    ap.add_argument("--dev", type=Path, default=None,
                    help="an independent dynamic data set DIR/<action>/<video> (the dev and new runs; "
                         "skipped without it)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "learning")
    ap.add_argument("--tmp", type=Path, default=Path("/tmp") / f"flexstate-lc-{os.getpid()}")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", default="sim,dev,new", help="which runs: sim, dev, new (default all)")
    ap.add_argument("--limit", type=int, default=0, help="at most this many episodes a run (0: all; a smoke test)")
    a = ap.parse_args()
    a.tmp.mkdir(parents=True, exist_ok=True)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    runs = set(a.only.split(","))
    if a.dev is None and runs & {"dev", "new"}:
        print("learning_curve: no --dev data set: the dev and new runs are skipped", file=sys.stderr)
        runs -= {"dev", "new"}
    global LIMIT
    LIMIT = a.limit
    sim = a.sim
    if sim is None and "sim" in runs:
        sim = a.tmp / "sim"
        subprocess.run([sys.executable, "-m", "flexstate_service.cli", "simulate", "dynamic", "--per-class",
                        "success=16,failure=16", "-o", str(sim), "--seed", "13", "--quiet"], check=True)
    results: dict[str, Any] = {}
    if "sim" in runs:
        results["flexstate simulator (dynamic)"] = curve("sim", sim, a.tmp, a.seed)
    if "dev" in runs:
        results["dev set dynamic-mujoco"] = curve("dev", a.dev, a.tmp, a.seed)
    if "new" in runs:
        results["dev set, a new action on-line"] = curve("dev-new", a.dev, a.tmp, a.seed + 1, new_action=True)
    results["_meta"] = {"when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                        "seconds": round(time.time() - t0)}
    (a.out / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    plot(results, a.out / "learning_curve.png")
    if a.out.resolve().is_relative_to(ROOT / "docs"):
        write_section(results, a.out.resolve())
        print(f"wrote {a.out / 'results.json'}, {a.out / 'learning_curve.png'} and {a.out / 'learning-curve.md'}")
    else:
        print(f"wrote {a.out / 'results.json'} and {a.out / 'learning_curve.png'} (learning-curve.md only for --out under docs/)")


if __name__ == "__main__":
    main()
