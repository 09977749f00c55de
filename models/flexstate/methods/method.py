"""The one interface every method implements, and the registry of methods by name.

The daemon's pipeline, ``classify``, ``evaluate`` and the model file use a model only
through these members, so they never need to know which method is inside (as scikit-learn's
estimators share ``fit``/``predict``). Three methods implement it:

- ``paper`` (``flexstate.methods.paper.classify.PaperModel``): the paper's pipeline, kept exactly;
- ``flex`` (``flexstate.methods.flex.flexmethod.FlexMethodModel``): flexstate's own (object masks,
  silhouette numbers, a calibrated read-out over time, early decisions with a stated
  precision, novelty);
- ``events`` (``flexstate.methods.events.eventmethod.EventMethodModel``): flex's reader of the course of
  folds on a still scene, which ``flexstate train --preset static`` serves where it wins out
  of fold (``flexstate.methods.events.events``).

A new method: a class with these members (``Method``, ``LearningMethod``, and
``to_arrays``/``from_arrays`` for the model file), registered once in ``registry()``, and run
through the contract tests in tests/models/test_method_contract.py (which cover every
registered method).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["EpisodeEnd", "Decision", "OnlineStep", "ClassifyResult", "EpisodeReader", "Method", "LearningEpisodeReader",
           "LearningMethod", "METHODS", "registry", "check_frames", "UNKNOWN", "MethodBase", "episode_overlay",
           "MAX_OVERLAY_SIDE", "MAX_OVERLAY_LAYERS"]

UNKNOWN = "unknown"   # the action of a decision on an episode unlike every training episode
MAX_OVERLAY_SIDE = 64     # an overlay mask is at most this many cells on a side
MAX_OVERLAY_LAYERS = 4


@dataclass(frozen=True)
class Decision:
    action_index: int       # -1 for UNKNOWN
    action: str
    probability: float      # the method's probability that the action is right
    frame: int              # source frame number at which it was made
    reason: str = "early"   # "early", "final" or "novel"


@dataclass(frozen=True)
class OnlineStep:
    """What a method knows after one processed frame of an episode.

    log_likelihood : (A,) per-action log-likelihood (paper) or accumulated evidence (flex)
    posterior : (A,) the belief over actions
    state_posterior : (R,) over the method's states; map_state its argmax
    novel : the episode so far is unlike every training episode
    fired : the early decision made at this frame, if one was
    unknown_reason : why no early decision can come, if known ("novel_scene": the scene of
        the first frames is unlike every known one; the final answer still comes)
    """

    log_likelihood: np.ndarray
    posterior: np.ndarray
    state_posterior: np.ndarray
    map_state: int
    novel: bool = False
    fired: Decision | None = None
    unknown_reason: str | None = None


@dataclass(frozen=True)
class EpisodeEnd:
    """What an episode's end says, in one value: the final decision and the belief it was
    made on (the last step's for a reader that believes frame by frame; the only one for a
    reader that answers at the end only, the fold events)."""

    decision: Decision
    belief: OnlineStep


@dataclass
class ClassifyResult:
    action: str
    posterior: dict[str, float]
    log_likelihood: np.ndarray              # (A,)
    decision: Decision | None               # the early decision, if it fired
    trace: np.ndarray = field(repr=False)   # (T, A) per-frame action posterior
    frame_numbers: np.ndarray = field(repr=False)
    final: Decision | None = None           # the decision at the end (always made)
    novel: bool = False
    unknown_reason: str | None = None       # why no early decision could come ("novel_scene")


@runtime_checkable
class EpisodeReader(Protocol):
    """One episode's online state: batched evidence from frames, then one step per frame."""

    decision: Decision | None               # the early decision once made
    unknown_reason: str | None              # why no early decision can come ("novel_scene"), or None

    def evidence(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W) uint8 frames, in order -> per-frame evidence (B, ...), missing (B,)."""

    def step(self, evidence: np.ndarray | None, frame: int) -> OnlineStep:
        """Advance by one processed frame (evidence None when missing)."""

    def final(self, frame: int | None) -> EpisodeEnd | None:
        """The episode's end: its final decision and belief (None when no frame was processed)."""

    # Optional (not part of the protocol's isinstance check; ``episode_overlay`` calls it):
    # ``overlay(frame) -> dict[str, ndarray] | None``: what the method sees of the object in
    # ``frame`` (H, W) uint8, for a live view: named boolean masks of one shape, at most
    # MAX_OVERLAY_SIDE cells on a side and MAX_OVERLAY_LAYERS of them, each covering the
    # whole frame; None when there is nothing to show yet. It is called from another
    # thread than ``step`` (the daemon's preview encoder), so it must only read the
    # reader's state, and a picture a step out of date is fine.


@runtime_checkable
class Method(Protocol):
    method: str                      # the registry name
    actions: tuple[str, ...]
    meta: dict[str, Any]

    @property
    def model_id(self) -> str: ...
    @property
    def stride(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def frame_shape(self) -> tuple[int, int] | None: ...

    def new_episode(self, seed: int | None = None) -> EpisodeReader:
        """A fresh episode; ``seed`` overrides the model's for methods that draw random numbers."""

    def classify_frames(self, frames: np.ndarray, frame_numbers: np.ndarray | None = None
                        ) -> ClassifyResult: ...


@runtime_checkable
class LearningEpisodeReader(EpisodeReader, Protocol):
    """An episode reader made with ``record=True``: it keeps what learning needs of it."""

    def learning_data(self) -> dict[str, np.ndarray] | None:
        """The episode's numbers as the method learns them (``{name: (T, ...)}``), or None
        when not recording, empty, or too long to keep (``learning.MAX_RECORD_FRAMES``)."""


@runtime_checkable
class LearningMethod(Method, Protocol):
    """The learning half of the contract: what the daemon's learner, the refit gate and the
    model file use (every registered method has it; the contract tests check it).

    training : the kept episodes (``learning.TrainingSet``; None for a file written before
        episodes were kept); learn / refit return new models, this one is never changed.
    """

    training: Any

    def new_episode(self, seed: int | None = None, record: bool = False) -> EpisodeReader:
        """With ``record``: a ``LearningEpisodeReader``."""

    def training_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per array of ``learning_data``: its shape after the frame axis."""

    def learn(self, data: dict[str, np.ndarray], label: str, suspect: bool = False) -> LearningMethod:
        """This model plus one told episode (``suspect``: kept, never counted as evidence)."""

    def refit_actions(self) -> tuple[str, ...]:
        """The actions a refit would fit now (a new action joins once it has enough episodes)."""

    def refit(self) -> LearningMethod | None:
        """The model refitted on every kept episode, or None when it cannot be."""

    def answer_recorded(self, data: dict[str, np.ndarray]) -> tuple[str | None, float]:
        """The final answer (None: unknown) and its probability on a recorded episode."""

    def cv_fit(self, training: Any) -> LearningMethod:
        """The supervised part fitted on ``training`` alone (the gate's cross-validation)."""


class MethodBase:
    """What every method derives the same way from its ``config`` and ``meta``."""

    config: Any
    meta: dict[str, Any]

    @property
    def stride(self) -> int:
        return int(self.config.stride)

    @property
    def seed(self) -> int:
        return int(self.config.seed)

    @property
    def frame_shape(self) -> tuple[int, int] | None:
        fs = self.meta.get("frame_shape")
        return (int(fs[0]), int(fs[1])) if fs else None


def check_frames(frames: Any, frame_shape: tuple[int, int] | None, where: str = "frames") -> np.ndarray:
    """The door of every public per-frame entry: (T, H, W) uint8 of the model's frame size."""
    from flexstate.errors import DatasetError

    a = np.asarray(frames)
    if a.dtype != np.uint8:
        raise DatasetError(f"{where}: dtype {a.dtype}, need uint8 grey frames")
    if a.ndim != 3:
        raise DatasetError(f"{where}: shape {a.shape}, need (T, H, W) grey frames (one frame: frames[None])")
    if frame_shape is not None and tuple(a.shape[1:]) != tuple(frame_shape):
        from flexstate.io.data import frame_size_problem  # the one frame-size rule's words

        why = frame_size_problem(a.shape[1:], frame_shape, "the model's training frames")
        raise DatasetError(f"{where}: {why}")
    return a


def episode_overlay(reader: Any, frame: np.ndarray) -> dict[str, np.ndarray] | None:
    """The reader's ``overlay(frame)`` when its method has one (flex: its two object masks at
    64x64), else None (paper: its key points are the picture). Checked against the bounds."""
    fn = getattr(reader, "overlay", None)
    if fn is None:
        return None
    layers = fn(frame)
    if not layers:
        return None
    shapes = {np.shape(m) for m in layers.values()}
    if (len(layers) > MAX_OVERLAY_LAYERS or len(shapes) != 1
            or len(next(iter(shapes))) != 2 or max(next(iter(shapes))) > MAX_OVERLAY_SIDE):
        raise ValueError(f"overlay: {len(layers)} masks of shapes {sorted(shapes)}; need at most "
                         f"{MAX_OVERLAY_LAYERS} 2-D masks of one shape, sides <= {MAX_OVERLAY_SIDE}")
    return {str(k): np.asarray(m, dtype=bool) for k, m in layers.items()}


def run_episode(reader: EpisodeReader, frames: np.ndarray, frame_numbers: np.ndarray,
                actions: tuple[str, ...]) -> ClassifyResult:
    """Run one whole sequence through an episode reader as the daemon would, batch by batch."""
    T = len(frames)
    if T == 0:
        raise ValueError("cannot classify an empty sequence")
    trace = np.empty((T, len(actions)))
    step = None
    novel = False
    for lo in range(0, T, 64):
        ev, missing = reader.evidence(frames[lo:lo + 64])
        for j in range(len(missing)):
            t = lo + j
            step = reader.step(None if missing[j] else ev[j], int(frame_numbers[t]))
            trace[t] = step.posterior
            novel = step.novel
    assert step is not None
    last = reader.final(int(frame_numbers[-1]))
    final = last.decision if last is not None else None
    end = last.belief if last is not None else step     # the trace stays what was believed frame by frame
    novel = novel or end.novel
    a = int(np.argmax(end.posterior))
    return ClassifyResult(
        action=final.action if final is not None else actions[a],
        posterior={n: float(p) for n, p in zip(actions, end.posterior, strict=True)},
        log_likelihood=end.log_likelihood, decision=reader.decision, trace=trace,
        frame_numbers=np.asarray(frame_numbers), final=final, novel=novel,
        unknown_reason=end.unknown_reason)


def registry() -> dict[str, type]:
    """Every method's class by its name (the model file's ``method``): the one place a method
    is registered; ``persist`` saves and loads through it (``to_arrays``/``from_arrays``)."""
    from flexstate.methods.events.eventmethod import EventMethodModel
    from flexstate.methods.flex.flexmethod import FlexMethodModel
    from flexstate.methods.paper.classify import PaperModel

    return {"paper": PaperModel, "flex": FlexMethodModel, "events": EventMethodModel}


class _Methods:
    """``METHODS[name]`` -> the model class (imported on first use: no import circle)."""

    names = ("flex", "paper")      # what --method offers; "events" is what train --preset static may serve

    def __getitem__(self, name: str) -> type:
        from flexstate.errors import ConfigError

        reg = registry()
        if name not in reg:
            raise ConfigError(f"method={name!r}: choose one of {sorted(reg)}")
        return reg[name]


METHODS = _Methods()
