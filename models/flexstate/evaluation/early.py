"""Early decisions measured: flexstate's method beside the paper's, on the same splits.

The paper's repeated-split protocol (``flexstate.evaluation.evaluate``: ``train_per_class`` sequences
of each action train, the rest test, everything that learns refitted per split), run for
both methods on the *same* splits (the same random draws as ``flexstate evaluate --method
paper``, so the paper's final accuracy here is that protocol's). The split-independent work
is done once per sequence: the paper's shape contexts (``classify.extract_features``), the
flex method's silhouette numbers with velocities for both mask polarities. Per split each
method is fitted on the training sequences only and every test sequence is run through its
episode reader online, one processed frame at a time, recording

- the final action (the flex method may answer ``"unknown"`` for a novel episode: counted
  wrong, and its rate reported),
- the early decision (processed frame index, source frame, action, probability),
- the per-frame belief trace (and, for flex, the per-frame novelty flag).

Per method: final balanced accuracy (mean and spread over splits), the pooled precision of
the early decisions with its Clopper-Pearson 95 % interval, the share decided early at all,
the share decided *right* by a deadline, the mean earliness (processed frames used / the
sequence's processed frames; undecided sequences are decided at the end, earliness 1), the
harmonic mean of accuracy and earliness as early-classification papers report it
(``HM = 2 acc (1 - e) / (acc + 1 - e)``, acc the accuracy of the decisions, early or at the
end), and the trade-off curve: for a sweep of thresholds on each method's belief (with its
own ``k`` frames rule), the accuracy of the decisions against the earliness.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.config import FlexConfig, ModelConfig
from flexstate.evaluation.evaluate import random_splits
from flexstate.methods.events.eventmethod import best_reader
from flexstate.methods.events.events import CHOOSE_AT
from flexstate.methods.events.foldshape import N_SHAPE
from flexstate.methods.flex.backoff import BACKOFF_REASON, final_only, served
from flexstate.methods.flex.flexmethod import FlexMethodModel
from flexstate.methods.flex.readout import velocity_features
from flexstate.methods.flex.silhouette import POLARITIES, sequence_silhouettes
from flexstate.methods.method import Decision
from flexstate.methods.paper.classify import PaperModel, SequenceFeatures, fit_from_features
from flexstate.methods.stopping import clopper_pearson, first_decisions

__all__ = ["EpisodeRecord", "MethodSummary", "Comparison", "flex_numbers", "compare",
           "tradeoff", "summarise", "write_comparison", "comparison_table",
           "THRESHOLDS"]

COMPARED = ("flex", "paper")   # the methods a comparison puts side by side (not the registry)
THRESHOLDS = np.r_[np.arange(0.50, 0.99, 0.01), 0.99, 0.995, 0.999]


@dataclass
class EpisodeRecord:
    """One test sequence of one split, read online by one method."""

    split: int
    index: int                      # the sequence's index in the data set
    truth: int                      # action index
    final: int                      # final action index; -1 = "unknown" (novel)
    early_t: int | None             # processed-frame index of the early decision
    early_frame: int | None         # its source frame
    early_action: int | None
    early_probability: float | None
    n_frames: int                   # processed frames of the sequence
    n_source: int                   # source frames (last frame number + 1)
    trace: np.ndarray = field(repr=False)          # (T, A) belief per processed frame
    blocked: np.ndarray = field(repr=False)        # (T,) bool: no early decision possible (novel)
    frame_numbers: np.ndarray = field(repr=False)  # (T,)

    @property
    def novel(self) -> bool:
        return self.final < 0


@dataclass
class MethodSummary:
    method: str
    rule: str                                   # the operating rule, in words
    final_balanced_accuracy: float              # mean over splits
    final_balanced_accuracy_sd: float           # spread (sd) over splits
    final_balanced_accuracy_range: tuple[float, float]
    final_recall: dict[str, float]              # pooled
    novel_rate: float                           # share answered "unknown" (counted wrong)
    n_test: int                                 # test sequences, pooled over splits
    decided: float                              # share with an early decision
    n_decided: int
    early_precision: float | None               # pooled, right / decided
    early_precision_ci: tuple[float, float]
    right_by_deadline: float                    # share decided right by the deadline
    earliness: float                            # mean, undecided = 1
    earliness_decided: float | None             # mean over the decided only
    decision_accuracy: float                    # accuracy of the decisions, early or at the end
    harmonic_mean: float
    tradeoff: dict[str, list[float]]            # threshold, decided, accuracy, earliness, hm
    rate_over_time: list[float]                 # balanced rate of argmax belief, per processed frame
    estimates: list[dict[str, Any]] = field(default_factory=list)   # flex: per split, cross-validated


@dataclass
class Comparison:
    actions: list[str]
    counts: dict[str, int]
    repeats: int
    train_per_class: int
    stride: int
    deadline: str                               # e.g. "frame 264" or "75% of the sequence"
    methods: dict[str, MethodSummary]
    meta: dict[str, Any] = field(default_factory=dict)
    records: dict[str, list[EpisodeRecord]] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """Everything but the traces (those go to traces.npz)."""
        out = {k: v for k, v in asdict(self).items() if k != "records"}
        out["episodes"] = {m: [{"split": r.split, "index": r.index, "truth": self.actions[r.truth],
                                "final": "unknown" if r.final < 0 else self.actions[r.final],
                                "early_frame": r.early_frame,
                                "early_action": None if r.early_action is None else self.actions[r.early_action],
                                "early_probability": r.early_probability, "n_frames": r.n_frames}
                               for r in recs] for m, recs in self.records.items()}
        return out


# -- the split-independent part -------------------------------------------------------------
def flex_numbers(sequences: Sequence[np.ndarray], config: FlexConfig,
                 progress: Callable[[int], None] | None = None) -> dict[str, list[np.ndarray]]:
    """Silhouette numbers with velocities of every (strided) sequence, per polarity the
    config allows (both for ``polarity="auto"``), as ``FlexMethodModel.fit`` computes them."""
    polarities = POLARITIES if config.polarity == "auto" else (config.polarity,)
    out: dict[str, list[np.ndarray]] = {p: [] for p in polarities}
    for s in sequences:
        for p in polarities:
            out[p].append(velocity_features(sequence_silhouettes(s, p, config.mask_threshold), config.lags))
        if progress:
            progress(1)
    return out


# -- the online readers ---------------------------------------------------------------------
def _run_flex(model: FlexMethodModel, numbers: np.ndarray, frame_numbers: np.ndarray,
              scene: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, Any, Any]:
    """One sequence through FlexEpisode.step, as the daemon runs it (the per-frame numbers
    are the tracker's; the episode forms the velocities itself; ``scene``, its first frame's
    scene features, is checked as the reader checks it)."""
    reader = model.new_episode()
    if scene is not None:
        reader.see_scene(scene)
    d = numbers.shape[1] // (1 + len(model.config.lags))   # the numbers, then their velocities
    T = len(numbers)
    trace = np.empty((T, len(model.actions)))
    blocked = np.zeros(T, bool)
    for t in range(T):
        st = reader.step(numbers[t, :d], int(frame_numbers[t]))
        trace[t] = st.posterior
        blocked[t] = st.novel
    end = reader.final(int(frame_numbers[-1]))
    return trace, blocked, reader.decision, None if end is None else end.decision


def _balanced_accuracy(pred: np.ndarray, truth: np.ndarray, n_actions: int) -> float:
    rec = [float((pred[truth == a] == a).mean()) for a in range(n_actions) if (truth == a).any()]
    return float(np.mean(rec))


def _hm(acc: float, earliness: float) -> float:
    e = 1.0 - earliness
    return float(2 * acc * e / (acc + e)) if acc + e > 0 else 0.0


def tradeoff(records: Sequence[EpisodeRecord], k: int, min_frames: int,
             thresholds: Sequence[float] = THRESHOLDS) -> dict[str, list[float]]:
    """Per threshold: the share decided early, the accuracy of the decisions (undecided
    sequences decided at the end, by the final answer) and the mean earliness."""
    out: dict[str, list[float]] = {"threshold": [], "decided": [], "accuracy": [], "earliness": [], "hm": []}
    # All traces at once, NaN past each one's end (which breaks a streak, as an end does).
    T = max(len(r.trace) for r in records)
    proba = np.full((len(records), T, records[0].trace.shape[1]), np.nan)
    blocked = np.zeros((len(records), T), bool)
    for i, r in enumerate(records):
        proba[i, :len(r.trace)] = r.trace
        blocked[i, :len(r.blocked)] = r.blocked
    final = np.array([r.final for r in records])
    truth = np.array([r.truth for r in records])
    n_frames = np.array([r.n_frames for r in records], float)
    for thr in thresholds:
        t, a = first_decisions(proba, float(thr), k, min_frames, blocked)
        fired = t >= 0
        right = int(np.where(fired, a == truth, final == truth).sum())
        when = np.where(fired, (t + 1) / n_frames, 1.0)
        acc, e = right / len(records), float(np.mean(when))
        fired = int(fired.sum())
        for key, v in (("threshold", float(thr)), ("decided", fired / len(records)), ("accuracy", acc),
                       ("earliness", e), ("hm", _hm(acc, e))):
            out[key].append(round(v, 6))
    return out


def _deadline_of(r: EpisodeRecord, deadline_frame: int | None, deadline_fraction: float | None) -> float:
    if deadline_frame is not None:
        return float(deadline_frame)
    return float(deadline_fraction if deadline_fraction is not None else 1.0) * r.n_source


def summarise(method: str, records: Sequence[EpisodeRecord], actions: Sequence[str], *, k: int,
              min_frames: int, rule: str, deadline_frame: int | None = None,
              deadline_fraction: float | None = None,
              thresholds: Sequence[float] = THRESHOLDS) -> MethodSummary:
    A = len(actions)
    splits = sorted({r.split for r in records})
    bal = []
    for s in splits:
        rs = [r for r in records if r.split == s]
        bal.append(_balanced_accuracy(np.array([r.final for r in rs]), np.array([r.truth for r in rs]), A))
    pred = np.array([r.final for r in records])
    truth = np.array([r.truth for r in records])
    recall = {a: float((pred[truth == i] == i).mean()) for i, a in enumerate(actions) if (truth == i).any()}
    fired = [r for r in records if r.early_t is not None]
    right = sum(r.early_action == r.truth for r in fired)
    by_deadline = 0
    when, dec_right = [], 0
    for r in records:
        dl = _deadline_of(r, deadline_frame, deadline_fraction)
        if r.early_t is not None:
            by_deadline += r.early_action == r.truth and r.early_frame <= dl
            when.append((r.early_t + 1) / r.n_frames)
            dec_right += r.early_action == r.truth
        else:
            # decided at the end: right by the deadline only if the sequence ends by it
            by_deadline += r.final == r.truth and r.frame_numbers[-1] <= dl
            when.append(1.0)
            dec_right += r.final == r.truth
    n = len(records)
    acc, e = dec_right / n, float(np.mean(when))
    # Balanced rate of the argmax belief at each processed frame (novel: wrong from then on).
    T = max(r.n_frames for r in records)
    hit = np.zeros((A, T))
    cnt = np.zeros((A, T))
    for r in records:
        ok = (r.trace.argmax(1) == r.truth) & ~r.blocked
        hit[r.truth, :r.n_frames] += ok
        cnt[r.truth, :r.n_frames] += 1
    present = cnt.sum(1) > 0
    rate = (hit[present] / np.maximum(cnt[present], 1)).mean(0)
    return MethodSummary(
        method=method, rule=rule,
        final_balanced_accuracy=float(np.mean(bal)), final_balanced_accuracy_sd=float(np.std(bal)),
        final_balanced_accuracy_range=(float(np.min(bal)), float(np.max(bal))), final_recall=recall,
        novel_rate=float(np.mean(pred < 0)), n_test=n, decided=len(fired) / n, n_decided=len(fired),
        early_precision=right / len(fired) if fired else None,
        early_precision_ci=clopper_pearson(int(right), len(fired)),
        right_by_deadline=by_deadline / n, earliness=e,
        earliness_decided=float(np.mean([(r.early_t + 1) / r.n_frames for r in fired])) if fired else None,
        decision_accuracy=acc, harmonic_mean=_hm(acc, e),
        tradeoff=tradeoff(records, k, min_frames, thresholds), rate_over_time=rate.tolist())


# -- the protocol ---------------------------------------------------------------------------
def compare(labels: Sequence[str], *, flex_config: FlexConfig, paper_config: ModelConfig,
            numbers: dict[str, list[np.ndarray]], features: Sequence[SequenceFeatures],
            frame_numbers: Sequence[np.ndarray], repeats: int = 20, train_per_class: int = 6,
            seed: int = 0, deadline_frame: int | None = None, deadline_fraction: float | None = None,
            thresholds: Sequence[float] = THRESHOLDS, cut_training: bool = False, backoff: bool = True,
            events: np.ndarray | dict[str, np.ndarray] | None = None,
            progress: Callable[[int], None] | None = None, scenes: np.ndarray | None = None) -> Comparison:
    """Both methods on the same ``repeats`` random splits.

    numbers : per polarity, (T_i, (1 + len(lags)) d) silhouette numbers with velocities (``flex_numbers``)
    features : the paper's shape contexts (``classify.extract_features``)
    frame_numbers : source frame number of every processed frame of every sequence
    deadline_frame / deadline_fraction : "right by the deadline" = by that source frame / by
        that fraction of the sequence's source frames (at most one; neither: the end)
    backoff : where a split's silhouette read-out gains no evidence, read its test sequences
        with the paper's model final-only, as ``flexstate train`` does (flexstate.methods.flex.backoff)
    events : the still-scene readers' numbers of every sequence at full rate, {reader: (N, n)}
        (``flexstate.methods.events.eventmethod.READERS``; an (N, 4) array: the fold events alone): the static
        preset. Where a split's better reader (``best_reader``) reaches CHOOSE_AT out of fold,
        its test sequences are read by it as ``flexstate train`` serves it (the fold events at
        the end only, the folded shape early at a stage of the folds, ``StageRule.first``)
    scenes : (N, N_SCENE) each sequence's scene features (``flexstate.methods.flex.scene``): the flex model
        of a split knows its training scenes and reads a test sequence in a novel one with no
        early decision, as the served model does (None: no scene check)
    cut_training : cut the flex method's training sequences of each split to the shortest of
        them (a workaround: ``TimeReadout.fit`` fails on sequences of unequal length when one
        is shorter than its time axis, as on the static simulator; test sequences are not cut)
    """
    if deadline_frame is not None and deadline_fraction is not None:
        raise ValueError("give deadline_frame or deadline_fraction, not both")
    still = None if events is None else (dict(events) if isinstance(events, dict) else {"events": events})
    labels = list(labels)
    actions = sorted(set(labels))
    if len(actions) < 2:
        raise ValueError(f"need at least two actions, got {actions}")
    counts = {a: labels.count(a) for a in actions}
    for a, n in counts.items():
        if n <= train_per_class:
            raise ValueError(f"action {a!r} has {n} sequences; need more than "
                             f"train_per_class={train_per_class} to leave some for testing")
    if flex_config.stride != paper_config.stride:
        raise ValueError(f"the methods' strides differ ({flex_config.stride} vs {paper_config.stride}); "
                         "compare them on the same frames")
    n_seq = len(labels)
    for p, seqs in numbers.items():
        if len(seqs) != n_seq:
            raise ValueError(f"numbers[{p!r}]: {len(seqs)} sequences for {n_seq} labels")
    if len(features) != n_seq or len(frame_numbers) != n_seq:
        raise ValueError("features, frame_numbers and labels must have one entry per sequence")
    y = np.array([actions.index(lab) for lab in labels])
    records: dict[str, list[EpisodeRecord]] = {m: [] for m in COMPARED}
    estimates: list[dict[str, Any]] = []
    # The same splits as flexstate.evaluation.evaluate.evaluate: the paper's numbers are its protocol's.
    for rep, (train, test) in enumerate(random_splits(labels, repeats, train_per_class, seed)):
        # flex
        fcfg = flex_config.replace(seed=flex_config.seed + rep)
        cut = min(len(numbers[next(iter(numbers))][i]) for i in train) if cut_training else None
        flex = FlexMethodModel.fit_from_numbers({p: [s[i][:cut] for i in train] for p, s in numbers.items()},
                                                y[train], fcfg, actions=actions,
                                                scenes=None if scenes is None else scenes[train])
        # paper, at its preset (R, Q)
        pcfg = paper_config.replace(seed=paper_config.seed + rep)
        paper = fit_from_features([features[i] for i in train], [labels[i] for i in train], pcfg,
                                  actions=actions)
        reader = None
        kind = None
        if still is not None:       # as `train --preset static`: the better still-scene reader, if it wins
            kind, reader, _ = best_reader({k: X[train] for k, X in still.items()}, y[train], len(actions))
            if not reader.wins:
                reader = kind = None
        backed_off = served(reader is not None, flex, backoff) == "backoff"   # as train decides
        estimates.append({"split": rep, "polarity": flex.polarity, "backoff": backed_off,
                          "events": reader is not None, "still_reader": kind, **flex.meta.get("estimates", {})})
        if reader is not None:      # what `flexstate train --preset static` serves then
            for i in test:
                fn = np.asarray(frame_numbers[i])
                # as EventEpisode.final: novel -> unknown (-1), else the nearest neighbours' answer
                x = still[kind][i]
                final = -1 if reader.is_novel(x) else int(np.argmax(reader.predict_proba(x)))
                trace = np.full((len(fn), len(actions)), 1.0 / len(actions))
                # The folded shape's early decision at a stage of the folds: its numbers were
                # read at every source frame, the trace is at the flex stride's frames.
                dec, early_t = None, None
                said = reader.stages_.first(x[N_SHAPE:]) if getattr(reader, "stages_", None) else None
                if said is not None:
                    frame, c, p = said
                    dec = Decision(c, actions[c], p, int(frame), "early")
                    early_t = min(int(np.searchsorted(fn, frame)), len(fn) - 1)
                    trace[early_t:] = (1.0 - p) / max(len(actions) - 1, 1)
                    trace[early_t:, c] = p
                records["flex"].append(_record(rep, i, y[i], final, dec, trace, np.zeros(len(fn), bool), fn,
                                               early_t))
        elif backed_off:      # what `flexstate train` serves then (flexstate.methods.flex.backoff)
            records["flex"] += _paper_records(final_only(paper, BACKOFF_REASON), rep, test, y, features, actions)
        else:
            for i in test:
                fn = np.asarray(frame_numbers[i])
                trace, blocked, dec, fin = _run_flex(flex, numbers[flex.polarity][i], fn,
                                                     None if scenes is None else scenes[i])
                records["flex"].append(_record(rep, i, y[i], fin.action_index, dec, trace, blocked, fn))
        records["paper"] += _paper_records(paper, rep, test, y, features, actions)
        if progress:
            progress(1)
    if deadline_frame is not None:
        deadline = f"frame {deadline_frame}"
    elif deadline_fraction is not None:
        deadline = f"{deadline_fraction:.0%} of the sequence"
    else:
        deadline = "the end of the sequence"
    dc = paper_config.decision
    thr = [e.get("threshold") for e in estimates]
    flex_rule = (f"calibrated belief >= a threshold chosen per split by cross-validation for precision "
                 f"{flex_config.target_precision:.2f} (chosen: "
                 f"{_describe_thresholds(thr)}), held {flex_config.k} frames")
    names = {"events": "the fold-event reader (final decisions only)",
             "shape": "the folded-shape reader (early at a stage of the folds its record vouches for)"}
    for kind, name in names.items():
        n_kind = sum(e.get("still_reader") == kind for e in estimates)
        if n_kind:
            flex_rule += (f"; {name} on {n_kind} of {repeats} splits "
                          f"(its leave-one-out balanced accuracy >= {CHOOSE_AT}, the better of the two)")
    n_back = sum(bool(e.get("backoff")) for e in estimates)
    if n_back:
        flex_rule += (f"; backed off to the paper's HMM, final decisions only, on {n_back} of {repeats} splits "
                      "(no time of the silhouette read-out gained evidence)")
    summaries = {
        "flex": summarise("flex", records["flex"], actions, k=flex_config.k, min_frames=flex_config.min_frames,
                          rule=flex_rule, deadline_frame=deadline_frame, deadline_fraction=deadline_fraction,
                          thresholds=thresholds),
        "paper": summarise("paper", records["paper"], actions, k=dc.k, min_frames=dc.min_frames,
                           rule=f"posterior >= {dc.threshold:.2f} for {dc.k} frames, after {dc.min_frames}",
                           deadline_frame=deadline_frame, deadline_fraction=deadline_fraction,
                           thresholds=thresholds),
    }
    summaries["flex"].estimates = estimates
    return Comparison(actions=actions, counts=counts, repeats=repeats, train_per_class=train_per_class,
                      stride=flex_config.stride, deadline=deadline, methods=summaries,
                      meta={"flex_config": flex_config.to_dict(),
                            "paper": {"n_states": paper_config.n_states,
                                      "n_components": paper_config.n_components,
                                      "n_keypoints": paper_config.features.n_keypoints,
                                      "n_shapemes": paper_config.n_shapemes},
                            "seed": seed, "cut_training": cut_training, "backoff": backoff,
                            "events": events is not None},
                      records=records)


def _paper_records(paper: PaperModel, rep: int, test: Sequence[int], y: np.ndarray,
                   features: Sequence[SequenceFeatures], actions: Sequence[str]) -> list[EpisodeRecord]:
    out = []
    for i in test:
        res = paper.classify_features(features[i])
        fn = np.asarray(features[i].frame_numbers)
        d = res.decision
        dec_t = None if d is None else int(np.flatnonzero(fn == d.frame)[0])
        out.append(_record(rep, i, y[i], actions.index(res.action), d, res.trace, np.zeros(len(fn), bool), fn, dec_t))
    return out


def _describe_thresholds(thr: Sequence[float | None]) -> str:
    vals = [t for t in thr if t is not None]
    none = len(thr) - len(vals)
    parts = []
    if vals:
        parts.append(f"{min(vals):.2f}-{max(vals):.2f}" if min(vals) != max(vals) else f"{vals[0]:.2f}")
    if none:
        parts.append(f"none on {none} of {len(thr)} splits")
    return "; ".join(parts)


def _record(split: int, index: int, truth: int, final: int, decision: Any, trace: np.ndarray,
            blocked: np.ndarray, frame_numbers: np.ndarray, early_t: int | None = None) -> EpisodeRecord:
    if decision is not None and early_t is None:
        early_t = int(np.flatnonzero(frame_numbers == decision.frame)[0])
    return EpisodeRecord(
        split=split, index=int(index), truth=int(truth), final=int(final),
        early_t=early_t if decision is not None else None,
        early_frame=None if decision is None else int(decision.frame),
        early_action=None if decision is None else int(decision.action_index),
        early_probability=None if decision is None else float(decision.probability),
        n_frames=len(trace), n_source=int(frame_numbers[-1]) + 1, trace=np.asarray(trace),
        blocked=np.asarray(blocked, bool), frame_numbers=np.asarray(frame_numbers))


# -- report ---------------------------------------------------------------------------------
def _f(x: float | None, nd: int = 2) -> str:
    return "–" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.{nd}f}"


def comparison_table(c: Comparison) -> str:
    """Both methods side by side."""
    ms = [c.methods[m] for m in COMPARED]
    rows = [
        ("final balanced accuracy (mean ± sd over splits)",
         [f"**{_f(m.final_balanced_accuracy)}** ± {_f(m.final_balanced_accuracy_sd)}" for m in ms]),
        ("final recall " + " / ".join(c.actions),
         [" / ".join(_f(m.final_recall.get(a)) for a in c.actions) for m in ms]),
        ("answered \"unknown\" (novel; counted wrong)", [_f(m.novel_rate) for m in ms]),
        ("early decisions: precision (95% CI)",
         [f"**{_f(m.early_precision)}** ({_f(m.early_precision_ci[0])}-{_f(m.early_precision_ci[1])}), "
          f"{round((m.early_precision or 0) * m.n_decided)}/{m.n_decided}" for m in ms]),
        ("decided early (share)", [_f(m.decided) for m in ms]),
        (f"decided right by {c.deadline}", [f"**{_f(m.right_by_deadline)}**" for m in ms]),
        ("earliness (undecided = 1)", [_f(m.earliness) for m in ms]),
        ("earliness of the early decisions", [_f(m.earliness_decided) for m in ms]),
        ("accuracy of the decisions (early, else final)", [_f(m.decision_accuracy) for m in ms]),
        ("HM of accuracy and 1 - earliness", [f"**{_f(m.harmonic_mean)}**" for m in ms]),
        ("best HM on the threshold sweep (at threshold)",
         [f"{_f(max(m.tradeoff['hm']))} ({_f(m.tradeoff['threshold'][int(np.argmax(m.tradeoff['hm']))])})"
          for m in ms]),
    ]
    lines = ["| | flex | paper |", "|---|---|---|"]
    lines += [f"| {name} | {a} | {b} |" for name, (a, b) in rows]
    return "\n".join(lines)


def _pyplot():
    from flexstate.evaluation.evaluate import _pyplot as p

    return p()


def plot_tradeoff(c: Comparison, path: Path) -> Path:
    """Accuracy of the decisions against earliness, a point per threshold, both methods; the
    operating rules marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.0), dpi=90)
    for j, m in enumerate(COMPARED):
        s = c.methods[m]
        tr = s.tradeoff
        ax.plot(tr["earliness"], tr["accuracy"], marker="o", ms=2.5, lw=1.2, color=f"C{j}",
                label=f"{m}: threshold sweep (best HM {max(tr['hm']):.2f})")
        ax.plot([s.earliness], [s.decision_accuracy], marker="*", ms=13, color=f"C{j}", ls="none",
                markeredgecolor="k", label=f"{m}: its rule (HM {s.harmonic_mean:.2f})")
    e = np.linspace(0.01, 1, 200)
    for hm in (0.6, 0.8):
        acc = hm * (1 - e) / (2 * (1 - e) - hm)
        ok = (acc > 0) & (acc <= 1) & (2 * (1 - e) - hm > 0)
        ax.plot(e[ok], acc[ok], color="grey", lw=0.6, ls=":")
        if ok.any():
            ax.annotate(f"HM {hm}", (e[ok][0], acc[ok][0]), fontsize=7, color="grey")
    ax.axhline(1 / len(c.actions), color="grey", lw=0.8, ls="--")
    ax.set_xlabel("earliness (share of the sequence used; undecided = 1)")
    ax.set_ylabel("accuracy of the decisions")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0.3, 1.02)
    ax.set_title(f"Accuracy vs earliness ({c.repeats} splits, {c.train_per_class}/class train)", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_rate_over_time(c: Comparison, path: Path) -> Path:
    """Balanced rate of each method's argmax belief at each processed frame."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.2), dpi=90)
    for j, m in enumerate(COMPARED):
        r = c.methods[m].rate_over_time
        ax.plot(np.arange(len(r)) * c.stride, r, lw=1.5, color=f"C{j}", label=m)
    ax.axhline(1 / len(c.actions), color="grey", lw=0.8, ls=":", label="chance")
    ax.set_xlabel("source frame")
    ax.set_ylabel("balanced rate (argmax belief)")
    ax.set_ylim(0, 1.02)
    ax.set_title("Accuracy over time", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_comparison(c: Comparison, out: Path, *, title: str = "flexstate: flex beside the paper") -> dict[str, Path]:
    """results.md, results.json, traces.npz and the two PNGs into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"tradeoff": plot_tradeoff(c, out / "tradeoff.png"),
             "rate": plot_rate_over_time(c, out / "rate_over_time.png")}
    (out / "results.json").write_text(json.dumps(c.to_dict(), indent=1))
    paths["json"] = out / "results.json"
    arrays = {}
    for m, recs in c.records.items():
        for j, r in enumerate(recs):
            arrays[f"{m}/{j:04d}/trace"] = r.trace.astype(np.float32)
            if m == "flex":
                arrays[f"{m}/{j:04d}/novel"] = r.blocked
    np.savez_compressed(out / "traces.npz", **arrays)
    paths["traces"] = out / "traces.npz"
    f, p = c.methods["flex"], c.methods["paper"]
    md = [f"# {title}", "",
          f"{c.repeats} random splits (the same for both methods), {c.train_per_class} training sequences "
          f"per action, the rest tested ({f.n_test} test readings pooled); sequences: "
          f"{', '.join(f'{a} {n}' for a, n in c.counts.items())}; stride {c.stride}. Each method refitted "
          "on every training split; every test sequence read online, frame by frame.", "",
          f"- flex: {f.rule}.",
          f"- paper: (R, Q) = ({c.meta['paper']['n_states']}, {c.meta['paper']['n_components']}), {p.rule}.",
          "",
          comparison_table(c), "",
          "Earliness = processed frames used / the sequence's processed frames (a sequence without an "
          "early decision is decided at its end: 1). HM = 2 acc (1 - e) / (acc + 1 - e) with acc the "
          "accuracy of the decisions. The sweep: the same rule at every threshold "
          f"{THRESHOLDS[0]:.2f}-{THRESHOLDS[-1]:.3f} on each method's belief (flex: calibrated belief, "
          f"k = {c.meta['flex_config']['k']}, novel episodes never decided early; paper: its posterior, "
          "k = 5).", "",
          "![accuracy vs earliness](tradeoff.png)", "",
          "![accuracy over time](rate_over_time.png)", ""]
    (out / "results.md").write_text("\n".join(md))
    paths["md"] = out / "results.md"
    return paths
