"""The paper's evaluation protocol (Sec. VI) and its tables and figures.

Repeated random splits: ``train_per_class`` sequences of each action train, the rest test;
everything that learns (shapemes, PCA, GMM, HMMs, the baselines) is refitted on each
training split only. The split-independent work (edges, key points, shape contexts) is done
once by the caller (``extract_features``) and passed in.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.config import ModelConfig
from flexstate.methods.paper.baselines import BagOfStatesSVM, LastFrameSVM, NearestSequenceDTW
from flexstate.methods.paper.classify import (
    PaperModel,
    SequenceFeatures,
    fit_codebook,
    fit_from_features,
    hard_states,
)
from flexstate.methods.paper.shapemes import shapeme_histograms

__all__ = ["GridResult", "Evaluation", "evaluate", "random_splits", "write_report", "plot_rate_over_time",
           "plot_single_frame_probe", "probe_summary",
           "plot_state_distribution", "plot_pca_trajectories", "PAPER_TABLE_I"]

# The paper's Table I (dynamic; docs/method.md, "Experiments and presets"):
# (R, Q) -> (TP = success recall, TN = failure recall).
PAPER_TABLE_I: dict[tuple[int, int], tuple[float, float]] = {
    (9, 3): (0.72, 0.70), (9, 5): (0.75, 0.67), (9, 7): (0.70, 0.63), (9, 9): (0.67, 0.67),
    (11, 3): (0.74, 0.69), (11, 5): (0.77, 0.68), (11, 7): (0.70, 0.69), (11, 9): (0.77, 0.66),
    (13, 3): (0.68, 0.70), (13, 5): (0.72, 0.72), (13, 7): (0.69, 0.70), (13, 9): (0.73, 0.68),
}


@dataclass
class GridResult:
    """Pooled over all repeats' test sequences for one (R, Q)."""

    n_states: int
    n_components: int
    recall: dict[str, float]                  # HMM, per action
    balanced_accuracy: float                  # HMM, mean of per-action recalls
    bos_svm_recall: dict[str, float]          # bag-of-states SVM on frames 1..T
    bos_svm_balanced_accuracy: float
    last_frame_svm_recall: dict[str, float]
    last_frame_svm_balanced_accuracy: float
    dtw_1nn_recall: dict[str, float]          # 1-NN under DTW on the shapeme histograms (not in the paper)
    dtw_1nn_balanced_accuracy: float
    rate_over_time: list[float]               # HMM balanced rate at processed frame t (argmax posterior)
    bos_rate_over_time: list[float]           # bag-of-states SVM on frames 1..t, balanced
    pooled_rate_over_time: list[float]        # HMM, plain fraction correct (follows the class mix)
    early_fired: float                        # fraction of test sequences with an early decision
    early_accuracy: float | None              # accuracy of the early decisions that fired
    early_frame_mean: float | None            # mean source frame of the early decision
    early_fraction_mean: float | None         # mean decision frame / sequence length


@dataclass
class Evaluation:
    actions: list[str]
    repeats: int
    train_per_class: int
    counts: dict[str, int]
    stride: int
    grid: list[GridResult]
    meta: dict[str, Any] = field(default_factory=dict)
    # The single-frame probe: an SVM like the last-frame one, trained and tested on the frame
    # at each relative position of the sequences (0 = first frame with evidence, 1 = last).
    # If some single frame already tells the actions apart, the temporal model is not needed.
    single_frame_positions: list[float] = field(default_factory=list)
    single_frame_rate: list[float] = field(default_factory=list)    # balanced, per position

    def best(self) -> int:
        """Index in ``grid`` of the (R, Q) with the highest HMM balanced accuracy."""
        return int(np.argmax([g.balanced_accuracy for g in self.grid]))

    def best_single_frame(self) -> tuple[float, float] | None:
        """(position, balanced rate) of the most telling single frame, if probed."""
        if not self.single_frame_rate:
            return None
        k = int(np.argmax(self.single_frame_rate))
        return self.single_frame_positions[k], self.single_frame_rate[k]

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Evaluation:
        """The inverse of :meth:`to_dict` (a ``results.json`` read back)."""
        return cls(**{**d, "grid": [GridResult(**g) for g in d["grid"]]})


def _recalls(pred: list[str], truth: list[str], actions: Sequence[str]) -> dict[str, float]:
    p, t = np.asarray(pred), np.asarray(truth)
    return {a: float((p[t == a] == a).mean()) if (t == a).any() else float("nan") for a in actions}


def _balanced(rec: dict[str, float]) -> float:
    return float(np.nanmean(list(rec.values())))


def random_splits(labels: Sequence[str], repeats: int, train_per_class: int, seed: int
                  ) -> list[tuple[list[int], list[int]]]:
    """The paper's repeated random splits: per repeat, ``train_per_class`` sequences of each
    action (sorted by name) drawn to train, the rest tested, one generator seeded ``seed``
    over all repeats. ``evaluate`` and ``early.compare`` share them, so the two protocols'
    numbers come from the same splits."""
    labels = list(labels)
    actions = sorted(set(labels))
    rng = np.random.default_rng(seed)
    by_action = {a: [i for i, lab in enumerate(labels) if lab == a] for a in actions}
    out = []
    for _ in range(repeats):
        train, test = [], []
        for a in actions:
            perm = rng.permutation(by_action[a])
            train += [int(i) for i in perm[:train_per_class]]
            test += [int(i) for i in perm[train_per_class:]]
        out.append((train, test))
    return out


def evaluate(features: Sequence[SequenceFeatures], labels: Sequence[str], config: ModelConfig, *,
             grid: Sequence[tuple[int, int]] | None = None, repeats: int = 100,
             train_per_class: int = 6, seed: int = 0, probe_positions: int = 21,
             progress: Callable[[int], None] | None = None) -> Evaluation:
    """Run the repeated-split protocol for every (R, Q) in ``grid`` (default: the config's),
    and the single-frame probe at ``probe_positions`` evenly spaced relative positions."""
    labels = list(labels)
    actions = sorted(set(labels))
    counts = {a: labels.count(a) for a in actions}
    for a, n in counts.items():
        if n <= train_per_class:
            raise ValueError(f"action {a!r} has {n} sequences; need more than "
                             f"train_per_class={train_per_class} to leave some for testing")
    grid = list(grid) if grid else [(config.n_states, config.n_components)]
    T_max = max(len(f.missing) for f in features)
    acc: dict[tuple[int, int], dict[str, Any]] = {
        g: {"pred": [], "truth": [], "bos": [], "last": [], "dtw": [], "early": [],
            # per action and processed frame t: hits of the HMM / the SVM, and how many sequences
            "hit_t": np.zeros((len(actions), T_max)), "bos_hit_t": np.zeros((len(actions), T_max)),
            "n_t": np.zeros((len(actions), T_max))} for g in grid}
    if probe_positions < 1:
        raise ValueError(f"probe_positions={probe_positions}: need at least 1 (the last frame)")
    positions = np.linspace(0.0, 1.0, probe_positions) if probe_positions > 1 else np.ones(1)
    probe_pred: list[list[str]] = [[] for _ in positions]
    probe_truth: list[str] = []
    for rep, (train, test) in enumerate(random_splits(labels, repeats, train_per_class, seed)):
        cfg_split = config.replace(seed=config.seed + rep)
        tr_feats = [features[i] for i in train]
        tr_labels = [labels[i] for i in train]
        shapemes = fit_codebook(tr_feats, cfg_split)
        sh_all = {i: shapeme_histograms(features[i].descriptors, shapemes) for i in train + test}
        probe_truth += [labels[i] for i in test]
        for k, pos in enumerate(positions):
            at = {i: _valid_at(sh_all[i], features[i].missing, pos) for i in train + test}
            svm = LastFrameSVM().fit(np.stack([at[i] for i in train]), tr_labels)
            pred = svm.predict(np.stack([at[i] for i in test]))
            probe_pred[k] += [str(p) for p in pred]
        last_pred = pred    # the positions end at 1: the last frame with evidence, the paper's baseline
        # Depends on the shapemes only, like the last-frame SVM: once per split, not per (R, Q).
        dtw = NearestSequenceDTW().fit([_valid(sh_all[i], features[i].missing) for i in train], tr_labels)
        dtw_pred = dtw.predict([_valid(sh_all[i], features[i].missing) for i in test])
        for R, Q in grid:
            cfg = cfg_split.replace(n_states=R, n_components=Q)
            model = fit_from_features(tr_feats, tr_labels, cfg, actions=actions, shapemes=shapemes)
            st = {i: hard_states(model.state_space, sh_all[i], features[i].missing) for i in train + test}
            bos = BagOfStatesSVM(n_states=R).fit([st[i] for i in train], tr_labels)
            a_ = acc[(R, Q)]
            for j, i in enumerate(test):
                f = features[i]
                res = model.classify_emissions(model.log_emissions_from_sh(sh_all[i]), f.missing,
                                               f.frame_numbers)
                truth = labels[i]
                a_["pred"].append(res.action)
                a_["truth"].append(truth)
                a_["last"].append(str(last_pred[j]))
                a_["dtw"].append(str(dtw_pred[j]))
                T = len(f.missing)
                correct_t = np.asarray(actions)[res.trace.argmax(axis=1)] == truth
                k = actions.index(truth)
                a_["hit_t"][k, :T] += correct_t
                a_["n_t"][k, :T] += 1
                bos_t = [bos.predict([st[i]], t)[0] for t in range(1, T + 1)]
                a_["bos_hit_t"][k, :T] += np.asarray(bos_t) == truth
                a_["bos"].append(bos_t[-1])
                d = res.decision
                n_src = int(f.frame_numbers[-1]) + 1
                a_["early"].append(None if d is None else (d.action == truth, d.frame, d.frame / n_src))
        if progress:
            progress(1)
    results = []
    for (R, Q), a_ in acc.items():
        rec = _recalls(a_["pred"], a_["truth"], actions)
        bos_rec = _recalls(a_["bos"], a_["truth"], actions)
        last_rec = _recalls(a_["last"], a_["truth"], actions)
        dtw_rec = _recalls(a_["dtw"], a_["truth"], actions)
        fired = [e for e in a_["early"] if e is not None]
        n_t = np.maximum(a_["n_t"], 1)
        balanced_t = (a_["hit_t"] / n_t).mean(axis=0)
        bos_balanced_t = (a_["bos_hit_t"] / n_t).mean(axis=0)
        pooled_t = a_["hit_t"].sum(axis=0) / np.maximum(a_["n_t"].sum(axis=0), 1)
        results.append(GridResult(
            n_states=R, n_components=Q, recall=rec, balanced_accuracy=_balanced(rec),
            bos_svm_recall=bos_rec, bos_svm_balanced_accuracy=_balanced(bos_rec),
            last_frame_svm_recall=last_rec, last_frame_svm_balanced_accuracy=_balanced(last_rec),
            dtw_1nn_recall=dtw_rec, dtw_1nn_balanced_accuracy=_balanced(dtw_rec),
            rate_over_time=balanced_t.tolist(), bos_rate_over_time=bos_balanced_t.tolist(),
            pooled_rate_over_time=pooled_t.tolist(),
            early_fired=len(fired) / max(len(a_["early"]), 1),
            early_accuracy=float(np.mean([e[0] for e in fired])) if fired else None,
            early_frame_mean=float(np.mean([e[1] for e in fired])) if fired else None,
            early_fraction_mean=float(np.mean([e[2] for e in fired])) if fired else None))
    return Evaluation(actions=actions, repeats=repeats, train_per_class=train_per_class,
                      counts=counts, stride=config.stride, grid=results,
                      single_frame_positions=[float(p) for p in positions],
                      single_frame_rate=[_balanced(_recalls(p, probe_truth, actions)) for p in probe_pred])


def _valid(sh: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """The frames with evidence (all of them if none has any, so DTW has something)."""
    return sh[~missing] if (~missing).any() else sh


def _valid_at(sh: np.ndarray, missing: np.ndarray, position: float) -> np.ndarray:
    """The frame with evidence at relative ``position`` (0 first, 1 last) of the sequence."""
    ok = np.flatnonzero(~missing)
    return sh[ok[round(position * (len(ok) - 1))]] if len(ok) else np.zeros(sh.shape[1])


# -- report ---------------------------------------------------------------------------------
def _fmt(x: float | None) -> str:
    return "–" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.2f}"


def markdown_table(ev: Evaluation, paper: dict[tuple[int, int], tuple[float, float]] | None = None) -> str:
    """Table-I-style: one row per (R, Q); per-action recall, balanced accuracy, the baselines."""
    head = (["(R,Q)"] + [f"recall {a}" for a in ev.actions] + ["balanced acc.", "bag-of-states SVM",
            "last-frame SVM", "DTW 1-NN", "early fired", "early acc.", "early at (fraction)"])
    if paper:
        head += ["paper TP / TN"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in ev.grid:
        row = [f"({g.n_states},{g.n_components})"] + [_fmt(g.recall[a]) for a in ev.actions]
        row += [f"**{_fmt(g.balanced_accuracy)}**", _fmt(g.bos_svm_balanced_accuracy),
                _fmt(g.last_frame_svm_balanced_accuracy), _fmt(g.dtw_1nn_balanced_accuracy),
                _fmt(g.early_fired), _fmt(g.early_accuracy),
                _fmt(g.early_fraction_mean)]
        if paper:
            p = paper.get((g.n_states, g.n_components))
            row.append(f"{p[0]:.2f} / {p[1]:.2f}" if p else "–")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def probe_summary(ev: Evaluation) -> str:
    """One sentence: the most telling single frame against the HMM."""
    best = ev.best_single_frame()
    if best is None:
        return "Single-frame probe: not run."
    g = ev.grid[ev.best()]
    return (f"Single-frame probe (an SVM on one frame's shapeme histogram, at {len(ev.single_frame_rate)} "
            f"relative positions): the most telling frame is at position {best[0]:.2f} of the sequence "
            f"with balanced rate {best[1]:.2f}, the last frame {ev.single_frame_rate[-1]:.2f}; "
            f"the HMM on the whole sequence {g.balanced_accuracy:.2f}.")


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_rate_plot(plt: Any, fig: Any, ax: Any, ev: Evaluation, path: Path, *, xlabel: str,
                    title: str) -> Path:
    """The common part of the balanced-rate plots: chance line, axes, legend, file."""
    ax.axhline(1 / len(ev.actions), color="grey", lw=1, ls=":", label="chance")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("balanced classification rate")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{title} ({ev.repeats} random splits)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_rate_over_time(ev: Evaluation, path: Path, grid_index: int = 0) -> Path:
    """Paper Fig. 9: classification rate over time, HMM vs the bag-of-states SVM. Balanced
    (the mean of the per-action rates), so an unequal class mix does not pass for skill."""
    plt = _pyplot()

    g = ev.grid[grid_index]
    t = np.arange(1, len(g.rate_over_time) + 1) * ev.stride
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    ax.plot(t, g.rate_over_time, label=f"HMM (R={g.n_states}, Q={g.n_components})", lw=2)
    ax.plot(t, g.bos_rate_over_time, label="bag-of-states SVM", lw=1.5, ls="--")
    return _save_rate_plot(plt, fig, ax, ev, path, xlabel="source frame",
                           title="Classification rate over time")


def plot_single_frame_probe(ev: Evaluation, path: Path) -> Path:
    """Does any single frame tell the actions apart? The single-frame SVM's balanced rate at
    each relative position of the sequence, beside the HMM's final rate (best (R, Q))."""
    plt = _pyplot()

    g = ev.grid[ev.best()]
    fig, ax = plt.subplots(figsize=(6.4, 3.4), dpi=110)
    ax.plot(ev.single_frame_positions, ev.single_frame_rate, marker="o", ms=3, lw=1.5,
            label="single-frame SVM at that position")
    ax.axhline(g.balanced_accuracy, color="C3", lw=1.5,
               label=f"HMM on the whole sequence (R={g.n_states}, Q={g.n_components})")
    return _save_rate_plot(plt, fig, ax, ev, path,
                           xlabel="relative position in the sequence (0 = first frame, 1 = last)",
                           title="Single-frame probe")


def plot_state_distribution(model: PaperModel, features: Sequence[SequenceFeatures],
                            labels: Sequence[str], path: Path) -> Path:
    """Paper Fig. 7: how often each state is visited, per action (nearly the same)."""
    plt = _pyplot()

    R = model.n_states
    fig, ax = plt.subplots(figsize=(6.4, 3.4), dpi=110)
    w = 0.8 / len(model.actions)
    for k, a in enumerate(model.actions):
        states = np.concatenate([hard_states(model.state_space, shapeme_histograms(f.descriptors, model.shapemes),
                                             f.missing) for f, lab in zip(features, labels, strict=True) if lab == a])
        states = states[states >= 0]
        ax.bar(np.arange(R) + k * w - 0.4 + w / 2, np.bincount(states, minlength=R) / max(len(states), 1),
               width=w, label=a)
    ax.set_xlabel("state")
    ax.set_ylabel("fraction of frames")
    ax.set_xticks(range(R))
    ax.set_title("State distribution per action")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_pca_trajectories(model: PaperModel, features: Sequence[SequenceFeatures],
                          labels: Sequence[str], path: Path) -> Path:
    """Paper Fig. 4: the first three PCA components of SH over time, per action."""
    plt = _pyplot()

    n = min(3, model.state_space.n_components)
    fig, axes = plt.subplots(n, 1, figsize=(6.4, 1.9 * n + 0.6), dpi=110, sharex=True, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for f, lab in zip(features, labels, strict=True):
        x = model.state_space.transform(shapeme_histograms(f.descriptors, model.shapemes))
        x[f.missing] = np.nan
        c = colors[model.actions.index(lab) % len(colors)]
        for d in range(n):
            axes[d, 0].plot(f.frame_numbers, x[:, d], color=c, alpha=0.5, lw=1)
    for d in range(n):
        axes[d, 0].set_ylabel(f"PC {d + 1}")
    axes[-1, 0].set_xlabel("source frame")
    handles = [plt.Line2D([], [], color=colors[k % len(colors)], label=a) for k, a in enumerate(model.actions)]
    axes[0, 0].legend(handles=handles, fontsize=8, loc="upper left")
    axes[0, 0].set_title("First PCA components of the shapeme histogram over time")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(ev: Evaluation, features: Sequence[SequenceFeatures], labels: Sequence[str],
                 config: ModelConfig, out: Path, *, title: str = "flexstate evaluation",
                 paper: dict[tuple[int, int], tuple[float, float]] | None = None) -> dict[str, Path]:
    """Write results.md, results.json and the three PNG figures into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    best = ev.best()
    g = ev.grid[best]
    full = fit_from_features(features, labels, config.replace(n_states=g.n_states, n_components=g.n_components),
                             actions=ev.actions)
    paths = {
        "rate": plot_rate_over_time(ev, out / "rate_over_time.png", best),
        "probe": plot_single_frame_probe(ev, out / "single_frame_probe.png"),
        "states": plot_state_distribution(full, features, labels, out / "state_distribution.png"),
        "pca": plot_pca_trajectories(full, features, labels, out / "pca_trajectories.png"),
    }
    (out / "results.json").write_text(json.dumps(ev.to_dict(), indent=1))
    paths["json"] = out / "results.json"
    md = [f"# {title}", "",
          f"{ev.repeats} random splits, {ev.train_per_class} training sequences per action, the rest "
          f"tested; sequences: {', '.join(f'{a} {n}' for a, n in ev.counts.items())}; stride {ev.stride}. "
          "Everything that learns is refitted on each training split.", "",
          markdown_table(ev, paper), "",
          f"Best (R,Q) = ({g.n_states},{g.n_components}): balanced accuracy {g.balanced_accuracy:.2f} "
          f"(bag-of-states SVM {g.bos_svm_balanced_accuracy:.2f}, last-frame SVM "
          f"{g.last_frame_svm_balanced_accuracy:.2f}, DTW 1-NN on the shapeme histograms "
          f"{g.dtw_1nn_balanced_accuracy:.2f}).", "",
          "![classification rate over time](rate_over_time.png)", "",
          probe_summary(ev), "",
          "![single-frame probe](single_frame_probe.png)", "",
          "![state distribution per action](state_distribution.png)", "",
          "![PCA trajectories](pca_trajectories.png)", ""]
    (out / "results.md").write_text("\n".join(md))
    paths["md"] = out / "results.md"
    return paths
