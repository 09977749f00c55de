"""What a model keeps of its training episodes, so that it can go on learning (issue 13).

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

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["EpisodeData", "TrainingSet", "LINEAGE_MAX", "MAX_RECORD_FRAMES", "with_lineage", "episode_counts",
           "fitted_episodes", "order_actions", "refit_actions"]

LINEAGE_MAX = 64        # ancestors kept in meta["lineage"]; older ones are dropped
# An episode reader records at most this many processed frames for learning (16 s at 1 kHz
# with every frame processed); a longer episode cannot be learnt (its outcome is rejected).
MAX_RECORD_FRAMES = 16_384


@dataclass(frozen=True)
class EpisodeData:
    """One episode as learning needs it.

    label : the action; arrays : method-specific per-frame arrays, every one with the same
    first dimension T (processed frames); online : learnt while serving.
    """

    label: str
    arrays: dict[str, np.ndarray]
    online: bool = False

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
        header = {"labels": self.labels(), "online": [bool(e.online) for e in self.episodes]}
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
        eps = [EpisodeData(str(lab), {k: v[i] for k, v in parts.items()}, bool(on))
               for i, (lab, on) in enumerate(zip(labels, online, strict=True))]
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
