"""What a model keeps of its training episodes, so that it can go on learning.

The paper's title is *on-line learning*: a model learns from outcomes told while it serves,
and a new action starts from its first episode. Each method keeps, per episode, only what its
own learning needs, never frames:

- ``paper``: the shapeme histograms (T, K) and missing flags (T,) of the processed frames;
  an outcome adds the episode's transition counts under the model's state space, and a refit
  fits PCA + GMM and recounts everything from these (the shapeme codebook is kept);
- ``flex``: the silhouette numbers with velocities (T, 16 (1 + len(lags))) of the model's polarity, what
  ``FlexMethodModel.fit_from_numbers`` takes; learning is a refit (a discriminative
  read-out has no counts to add to).

``TrainingSet`` is that list of episodes: label, per-frame arrays, and whether it was learnt
on-line. It travels in the model file as a handful of concatenated arrays (``persist``).
Everything here is pure: arrays in, arrays out.
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np

__all__ = ["EpisodeData", "TrainingSet", "LINEAGE_MAX", "MAX_RECORD_FRAMES", "SUSPECT_P", "GATE_TOLERANCE",
           "GATE_FOLDS", "GateVerdict", "gate", "episode_key", "with_lineage", "episode_counts", "fitted_episodes",
           "order_actions", "refit_actions", "is_suspect"]

LINEAGE_MAX = 64        # ancestors kept in meta["lineage"]; older ones are dropped
# An episode reader records at most this many processed frames for learning (16 s at 1 kHz
# with every frame processed); a longer episode cannot be learnt (its outcome is rejected).
MAX_RECORD_FRAMES = 16_384
# A told outcome is suspect when the model serving answers another action with at least this
# probability: it is still kept (and learnt by a refit, which the gate judges), never evidence.
SUSPECT_P = 0.9
GATE_TOLERANCE = 0.05   # a candidate may be this much less accurate than the model it replaces
GATE_FOLDS = 5          # folds of its cross-validation (3 refused honest adaptations: docs/scene.md)


def episode_key(arrays: dict[str, np.ndarray]) -> str:
    """A hash of an episode's numbers (names, shapes, values rounded to 6 decimals, so that
    the same video read twice gives the same key): the same content is learnt once."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.asarray(arrays[name])
        h.update(f"{name}{a.shape}{a.dtype.kind}".encode())
        if a.dtype.kind == "f":
            a = np.round(a.astype(np.float64), 6) + 0.0     # + 0.0: -0.0 hashes as 0.0
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:20]


@dataclass(frozen=True)
class EpisodeData:
    """One episode as learning needs it.

    label : the action; arrays : method-specific per-frame arrays, every one with the same
    first dimension T (processed frames); online : learnt while serving; suspect : a told
    outcome the model serving then contradicted with high confidence (``is_suspect``; never
    part of the gate's evidence); fitted : the model's read-out (or counts) was fitted on it.
    """

    label: str
    arrays: dict[str, np.ndarray]
    online: bool = False
    suspect: bool = False
    fitted: bool = True

    @property
    def key(self) -> str:
        return episode_key(self.arrays)

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.arrays.values()))) if self.arrays else 0

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))


@dataclass
class TrainingSet:
    """The episodes a model was fitted on or learnt from, in the order it saw them."""

    episodes: list[EpisodeData] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.episodes)

    def added(self, episode: EpisodeData) -> TrainingSet:
        """A new set with ``episode`` appended (the old one is not changed: a model in use
        keeps its own)."""
        return TrainingSet([*self.episodes, episode])

    def counts(self, *, online_only: bool = False) -> dict[str, int]:
        c = Counter(e.label for e in self.episodes if e.online or not online_only)
        return dict(sorted(c.items()))

    def labels(self) -> list[str]:
        return [e.label for e in self.episodes]

    def with_fitted(self, fitted: Sequence[bool]) -> TrainingSet:
        """The same episodes with these ``fitted`` flags (a refit says which it used)."""
        if len(fitted) != len(self.episodes):
            raise ValueError(f"{len(fitted)} flags for {len(self.episodes)} episodes")
        return TrainingSet([replace(e, fitted=bool(f)) for e, f in zip(self.episodes, fitted, strict=True)])

    def n_fitted(self) -> int:
        return sum(1 for e in self.episodes if e.fitted)

    def capped(self, per_action: int) -> tuple[TrainingSet, list[EpisodeData]]:
        """(kept, dropped): the on-line episodes of each action cut to the newest
        ``per_action``; the offline (trusted) episodes are always kept, in order."""
        seen: Counter[str] = Counter()
        keep = [True] * len(self.episodes)
        for i in range(len(self.episodes) - 1, -1, -1):
            e = self.episodes[i]
            if e.online:
                seen[e.label] += 1
                keep[i] = seen[e.label] <= per_action
        if all(keep):
            return self, []
        return (TrainingSet([e for e, k in zip(self.episodes, keep, strict=True) if k]),
                [e for e, k in zip(self.episodes, keep, strict=True) if not k])

    def arrays_of(self, name: str) -> list[np.ndarray]:
        return [e.arrays[name] for e in self.episodes]

    @property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self.episodes)

    # -- the model file ---------------------------------------------------------------
    def array_parts(self) -> tuple[dict[str, Any], dict[str, tuple[tuple[int, ...], list[np.ndarray]]]]:
        """(header, parts): the header holds labels and online flags; ``parts`` per array
        ``train.<name>`` (concatenated over the episodes, in order) its shape and the
        per-episode pieces, and ``train.lengths`` (N,). The model file writes the pieces one
        after the other, never concatenated."""
        header = {"labels": self.labels(), "online": [bool(e.online) for e in self.episodes],
                  "suspect": [bool(e.suspect) for e in self.episodes],
                  "fitted": [bool(e.fitted) for e in self.episodes]}
        lengths = np.array([e.n_frames for e in self.episodes], dtype=np.int64)
        parts: dict[str, tuple[tuple[int, ...], list[np.ndarray]]] = {"train.lengths": (lengths.shape, [lengths])}
        if self.episodes:
            for name, first in self.episodes[0].arrays.items():
                arrs = [e.arrays[name] for e in self.episodes]
                parts[f"train.{name}"] = ((int(lengths.sum()), *first.shape[1:]), arrs)
        return header, parts

    @classmethod
    def from_arrays(cls, header: dict[str, Any], arrays: dict[str, np.ndarray],
                    expected: dict[str, tuple[int, ...]]) -> TrainingSet:
        """From the arrays ``array_parts`` describes, as loaded; ``expected`` gives each
        array's trailing shape (``()`` for a flag per frame). Raises ValueError naming what
        does not fit."""
        labels, online = header.get("labels"), header.get("online")
        lengths = arrays.get("train.lengths")
        if not isinstance(labels, list) or not isinstance(online, list) or lengths is None:
            raise ValueError("training episodes: labels, online flags or lengths missing")
        if not (len(labels) == len(online) == len(lengths)) or not all(isinstance(x, str) and x for x in labels):
            raise ValueError(f"training episodes: {len(labels)} labels, {len(online)} flags, "
                             f"{len(lengths)} lengths")
        if np.any(lengths < 0):
            raise ValueError("training episodes: negative lengths")
        total = int(lengths.sum())
        parts: dict[str, list[np.ndarray]] = {}
        for name, tail in expected.items():
            a = arrays.get(f"train.{name}")
            if a is None:
                if not labels:
                    continue
                raise ValueError(f"array 'train.{name}' is missing")
            if a.shape != (total, *tail):
                raise ValueError(f"array 'train.{name}' has shape {a.shape}, the lengths need {(total, *tail)}")
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise ValueError(f"array 'train.{name}' holds non-finite values")
            parts[name] = np.split(a, np.cumsum(lengths)[:-1]) if len(lengths) else []
        # Files written before these flags: nothing suspect, the offline episodes fitted.
        suspect = header.get("suspect") or [False] * len(labels)
        fitted = header.get("fitted") or [not bool(on) for on in online]
        if not (len(suspect) == len(fitted) == len(labels)):
            raise ValueError(f"training episodes: {len(labels)} labels, {len(suspect)} suspect and "
                             f"{len(fitted)} fitted flags")
        eps = [EpisodeData(str(lab), {k: v[i] for k, v in parts.items()}, bool(on), bool(su), bool(fi))
               for i, (lab, on, su, fi) in enumerate(zip(labels, online, suspect, fitted, strict=True))]
        return cls(eps)


def with_lineage(meta: dict[str, Any], parent_id: str) -> dict[str, Any]:
    """Meta of a model learnt from the model ``parent_id``: ``learnt_from`` the parent and
    ``lineage`` its ancestors (oldest first, at most LINEAGE_MAX)."""
    out = dict(meta)
    out["lineage"] = [*list(meta.get("lineage") or []), parent_id][-LINEAGE_MAX:]
    out["learnt_from"] = parent_id
    return out


def episode_counts(meta: dict[str, Any], training: TrainingSet | None) -> tuple[dict[str, int], dict[str, int]]:
    """(training_episodes, online_episodes) per action: everything the model has learnt from,
    and what of it was learnt while serving. From the kept episodes when the model keeps its
    offline ones; a model file written before they were kept adds its on-line episodes to
    what ``flexstate train`` recorded (``meta["counts"]``)."""
    online = training.counts(online_only=True) if training is not None else {}
    if training is not None and any(not e.online for e in training.episodes):
        return training.counts(), online
    total = Counter({str(k): int(v) for k, v in (meta.get("counts") or {}).items()})
    total.update(online)
    return dict(sorted(total.items())), online


def fitted_episodes(meta: dict[str, Any]) -> int:
    """How many episodes the served model was fitted on (a refit from fewer would forget)."""
    if "fitted_episodes" in meta:
        return int(meta["fitted_episodes"])
    if "n_sequences" in meta:
        return int(meta["n_sequences"])
    return int(sum(int(v) for v in (meta.get("counts") or {}).values()))


def order_actions(known: Sequence[str], labels: Iterable[str]) -> tuple[str, ...]:
    """The model's actions, then new ones in the order they were first told."""
    out = list(known)
    for lab in labels:
        if lab not in out:
            out.append(lab)
    return tuple(out)


def refit_actions(actions: Sequence[str], training: TrainingSet | None, min_episodes: int) -> tuple[str, ...]:
    """The actions a refit would cover: every kept action with >= ``min_episodes`` episodes (a
    new action is held until it has them), the model's own ``actions`` first."""
    if training is None:
        return ()
    c = training.counts()
    return tuple(a for a in order_actions(actions, training.labels()) if c.get(a, 0) >= min_episodes)


# -- the gate on every refit ------------------------------------------------------------
class Learnable(Protocol):
    """What the gate needs of a model (every method has it): its actions, its kept episodes,
    ``answer_recorded(data) -> (action or None for "unknown", probability)`` on an episode's
    recorded numbers, and ``cv_fit(training)``: the supervised part of the model fitted on
    these episodes only (a cross-validation fold)."""

    actions: tuple[str, ...]
    training: TrainingSet | None

    def answer_recorded(self, data: dict[str, np.ndarray]) -> tuple[str | None, float]: ...

    def cv_fit(self, training: TrainingSet) -> Any: ...


def is_suspect(model: Learnable, data: dict[str, np.ndarray], label: str, p: float = SUSPECT_P
               ) -> tuple[bool, str | None, float]:
    """(suspect, the model's answer, its probability): ``model`` answers another known
    action than ``label`` with probability >= ``p`` ("unknown" is never a contradiction, nor
    is any answer to a label the model does not know: it cannot tell that action apart)."""
    if label not in model.actions:
        return False, None, 0.0
    answer, prob = model.answer_recorded(data)
    return (answer is not None and answer != label and prob >= p), answer, float(prob)


@dataclass(frozen=True)
class GateVerdict:
    """Whether a refitted model may replace the one serving, and why.

    current / candidate : cross-validated accuracy of each model's fitting on the evidence
    (None with no evidence); current_right / candidate_right of ``n`` evidence episodes
    (``n_trusted`` offline ones, ``n_told`` told outcomes that are not suspect); ``n_suspect``
    told outcomes left out of the evidence; ``in_sample`` evidence episodes scored by a full
    model because a fold could not be fitted."""

    passed: bool
    current: float | None
    candidate: float | None
    current_right: int
    candidate_right: int
    n: int
    n_trusted: int
    n_told: int
    n_suspect: int
    folds: int
    in_sample: int
    tolerance: float
    seconds: float
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _fold_of(evidence: list[EpisodeData], keys: list[str], folds: int) -> list[int]:
    """A stratified fold per evidence episode, from its content (the same evidence gets the
    same folds in both models' cross-validation, and in every run)."""
    out = [0] * len(evidence)
    by_label: dict[str, list[int]] = {}
    for i, e in enumerate(evidence):
        by_label.setdefault(e.label, []).append(i)
    offset = 0
    for label in sorted(by_label):
        for j, i in enumerate(sorted(by_label[label], key=lambda i: keys[i])):
            out[i] = (j + offset) % folds
        offset += len(by_label[label])
    return out


def _cv_answers(model: Learnable, evidence: list[EpisodeData], keys: list[str], fold: list[int],
                folds: int) -> tuple[list[str | None], int]:
    """``model``'s answer on every evidence episode, cross-validated: an episode ``model``
    was fitted on is answered by ``model.cv_fit`` of its fitted episodes without that
    episode's fold; one it was not fitted on, by ``model`` itself (out of sample already).
    A fold that cannot be fitted (too few episodes of an action) is answered by ``model``
    (counted as in-sample)."""
    fitted = [e for e in (model.training.episodes if model.training is not None else []) if e.fitted
              and e.label in model.actions]
    fitted_keys = [e.key for e in fitted]
    in_fit = set(fitted_keys)
    answers: list[str | None] = [None] * len(evidence)
    in_sample = 0
    for f in range(folds):
        idx = [i for i in range(len(evidence)) if fold[i] == f]
        inside = [i for i in idx if keys[i] in in_fit]
        sub: Any = model
        if inside:
            held = {keys[i] for i in idx}
            try:
                sub = model.cv_fit(TrainingSet([e for e, k in zip(fitted, fitted_keys, strict=True) if k not in held]))
            except Exception:  # noqa: BLE001 - too few episodes for a fold: judged in-sample, counted
                sub, in_sample = model, in_sample + len(inside)
        for i in idx:
            m = sub if keys[i] in in_fit else model
            answers[i] = m.answer_recorded(evidence[i].arrays)[0]
    return answers, in_sample


def gate(current: Learnable, candidate: Learnable, *, tolerance: float = GATE_TOLERANCE,
         folds: int = GATE_FOLDS) -> GateVerdict:
    """Whether ``candidate`` (a refit) may replace ``current`` (the model serving): it passes
    when its cross-validated accuracy on the evidence is not worse than ``current``'s by more
    than ``tolerance`` (or one episode, whichever is more).

    The evidence is what the user trusts, taken from ``candidate.training``: the offline
    episodes (``flexstate train`` fitted on them) and the told outcomes that are not suspect
    (``EpisodeData.suspect``: the model serving contradicted them with high confidence), of
    the actions ``candidate`` answers. Both models are judged on the same stratified folds of
    the evidence: an evidence episode a model was fitted on (its ``fitted`` flag) is answered
    by that model's fitting (``cv_fit``) on its own fitted episodes without the fold; one it
    was not fitted on (a told outcome ``current`` never saw) by the model itself. An answer
    is right when it is the episode's label ("unknown" is not). The candidate passes when it
    gets no more than max(1, tolerance x n) fewer of the n evidence episodes right than
    ``current`` (so at least ``current``'s accuracy minus ``tolerance``, and one episode of
    slack where n is small). So a refit fitted on wrong
    labels loses on the trusted episodes and is refused, while one that learnt another
    setup's honest outcomes keeps its accuracy on the old evidence and gains on the new.
    With no evidence the candidate passes (reason says so).

    Reusable for any refit: ``current`` and ``candidate`` need only the ``Learnable``
    interface (every method's model has it) and ``training`` sets with their flags."""
    t0 = time.monotonic()
    eps = candidate.training.episodes if candidate.training is not None else []
    acts = set(candidate.actions)
    evidence = [e for e in eps if e.label in acts and (not e.online or not e.suspect)]
    n_suspect = sum(1 for e in eps if e.online and e.suspect)
    keys = [e.key for e in evidence]
    # The same content twice is one piece of evidence.
    first = {k: i for i, k in reversed(list(enumerate(keys)))}
    evidence = [evidence[i] for i in sorted(first.values())]
    keys = [keys[i] for i in sorted(first.values())]
    n = len(evidence)
    common = dict(n=n, n_trusted=sum(1 for e in evidence if not e.online), n_told=sum(1 for e in evidence if e.online),
                  n_suspect=n_suspect, tolerance=float(tolerance))
    if n == 0:
        return GateVerdict(True, None, None, 0, 0, folds=0, in_sample=0, seconds=round(time.monotonic() - t0, 3),
                           reason="no evidence to judge by (no offline episode, no told outcome that is not suspect)",
                           **common)
    k = max(2, min(int(folds), n))
    fold = _fold_of(evidence, keys, k)
    cur, in_cur = _cv_answers(current, evidence, keys, fold, k)
    cand, in_cand = _cv_answers(candidate, evidence, keys, fold, k)
    right_cur = sum(a == e.label for a, e in zip(cur, evidence, strict=True))
    right_cand = sum(a == e.label for a, e in zip(cand, evidence, strict=True))
    acc_cur, acc_cand = right_cur / n, right_cand / n
    # One episode of slack at least: with a few dozen episodes one is cross-validation noise,
    # and an honest refit must not be refused for it.
    slack = max(1, int(tolerance * n + 1e-9))
    passed = right_cand >= right_cur - slack
    reason = (f"candidate {right_cand}/{n} right against {right_cur}/{n} "
              + ("(not worse)" if right_cand >= right_cur else
                 f"({right_cur - right_cand} fewer, within {slack})" if passed else
                 f"(worse by more than {slack} of {n}: {tolerance:g} of the evidence or one episode)"))
    return GateVerdict(passed, round(acc_cur, 4), round(acc_cand, 4), right_cur, right_cand, folds=k,
                       in_sample=in_cur + in_cand, seconds=round(time.monotonic() - t0, 3), reason=reason, **common)
