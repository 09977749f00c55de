"""flexstate's own method (``--method flex``, the default of both presets): see the object,
keep what decides the outcome, read it out over time with calibrated probabilities, decide
early only with a stated precision, and say "unknown" for an episode unlike the training.

Stages (each its own module): ``flexstate.methods.flex.silhouette`` (causal object masks, 16 numbers a
frame), ``flexstate.methods.flex.readout`` (velocities, per-time regressions, weighted evidence,
calibration, the stopping rule, novelty). This module is the fitted whole behind the
``flexstate.methods.method.Method`` interface, and its per-episode reader.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from flexstate.config import LEGACY, FlexConfig
from flexstate.errors import DatasetError
from flexstate.learning import (
    MAX_RECORD_FRAMES,
    EpisodeData,
    TrainingSet,
    fitted_episodes,
    refit_actions,
    with_lineage,
)
from flexstate.methods.flex.readout import TimeReadout, velocity_features
from flexstate.methods.flex.scene import N_FEATURES as N_SCENE
from flexstate.methods.flex.scene import SceneModel, first_frames_features, scene_features
from flexstate.methods.flex.silhouette import POLARITIES, SilhouetteTracker, sequence_silhouettes
from flexstate.methods.method import (
    UNKNOWN,
    ClassifyResult,
    Decision,
    EpisodeEnd,
    MethodBase,
    OnlineStep,
    check_frames,
    run_episode,
)
from flexstate.methods.stopping import StoppingRule, Streak, clopper_pearson

__all__ = ["FlexMethodModel", "FlexEpisode", "NOVEL_SCENE", "leave_one_scene_out", "pool_scene_outcomes",
           "describe_scenes"]

NOVEL_SCENE = "novel_scene"   # why an episode gets no early decision: its scene is unlike every known one


class FlexEpisode:
    """One episode: the tracker's causal background, the last frames' numbers (for the
    velocities over the config's lags), the read-out's accumulated evidence, the stopping rule's streak."""

    def __init__(self, model: FlexMethodModel, record: bool = False) -> None:
        self.model = model
        # For on-line learning: the read-out's input (numbers with velocities) at each step of
        # the model's clock, what ``fit_from_numbers`` takes of a training episode.
        self._rec: list[np.ndarray] | None = [] if record else None
        self.tracker = SilhouetteTracker(polarity=model.polarity, threshold=model.config.mask_threshold)
        self.state = model.readout.new_state()
        self._history: list[np.ndarray] = []
        self._lags = model.config.lags
        self._max_lag = max(self._lags)
        self.decision: Decision | None = None
        self._streak = Streak()
        self._posterior = np.full(len(model.actions), 1.0 / len(model.actions))
        self._novel = False
        self._novel_run = 0
        self._novelty = 0.0
        self._first_frame: int | None = None
        self._last: OnlineStep | None = None
        # The scene of the episode's first frame (``flexstate.methods.flex.scene``), and why no early
        # decision can come (NOVEL_SCENE), both known once the first frame is in.
        self.scene: np.ndarray | None = None
        self.unknown_reason: str | None = None
        self._known_scenes = model.scene

    def evidence(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = self.tracker.update(frames)
        if self.scene is None and len(frames):
            # The tracker's reference is the episode's first frame reduced: the scene is
            # decided there, once, before the object moves and long before min_frames.
            first = self.tracker._first
            assert first is not None
            self.see_scene(scene_features(first))
        return out, np.zeros(len(frames), dtype=bool)

    def see_scene(self, features: np.ndarray) -> None:
        """This episode's scene (N_SCENE,) features; novel against the model's known scenes
        means no early decision (``unknown_reason`` NOVEL_SCENE). ``evidence`` calls it on
        the first frame; a reader stepped on precomputed numbers (evaluation) calls it itself."""
        self.scene = np.asarray(features, dtype=np.float64)
        known = self._known_scenes
        self.unknown_reason = NOVEL_SCENE if known is not None and known.is_novel(self.scene) else None

    def step(self, evidence: np.ndarray | None, frame: int) -> OnlineStep:
        """One processed frame. The read-out's clock is the model's training stride in source
        frames since the episode's first: a daemon or ``classify`` that processes more often
        (``--stride 1`` with a model trained at 3) repeats the last belief between the
        model's frames, and a gap in the frame numbers advances the clock without evidence
        (stepping on another clock reads as novel: docs/results.md, *Small choices in flex's
        code, measured*)."""
        m = self.model
        if self._first_frame is None:
            self._first_frame = int(frame)
        t_idx, off = divmod(int(frame) - self._first_frame, m.stride)
        if self._last is not None and (off or t_idx < self.state.t):
            return OnlineStep(self._last.log_likelihood, self._last.posterior, self._last.state_posterior,
                              self._last.map_state, self._novel or self._scene_novel, None, self.unknown_reason)
        gap = t_idx - self.state.t
        if t_idx > self.state.t:
            self.state.t = t_idx          # frames of the model's clock that never came
        x = None
        if evidence is not None:
            h = self._history
            # As velocity_features: the frame `lag` steps back, the episode's first before it.
            first = h[0] if h else evidence
            x = np.concatenate([evidence] + [evidence - (h[-lag] if len(h) >= lag else first)
                                             for lag in self._lags])
            h.append(evidence)
            if len(h) > self._max_lag:
                h.pop(0)
            rec = self._rec
            if rec is not None and len(rec) <= MAX_RECORD_FRAMES:
                # A step of the clock that never came repeats the last numbers (the training
                # arrays have one row per step of the model's clock).
                rec.extend([rec[-1] if rec else x] * max(gap, 0))
                rec.append(x)
        p, novelty = m.readout.step(self.state, x)
        self._posterior = p
        self._novelty = novelty
        rule = m.rule
        n = self.state.t
        self._novel_run = self._novel_run + 1 if (novelty > 1.0 and n >= rule.min_frames) else 0
        self._novel = self._novel or self._novel_run >= rule.k
        fired = None
        pl = p.tolist()
        top = max(pl)
        a = pl.index(top)
        if self.decision is None and not self._novel and not self._scene_novel:
            # never decide on a strange-looking frame
            run = self._streak.update(a, top >= rule.threshold and novelty <= 1.0)
            if n >= rule.min_frames and run >= rule.k:
                fired = self.decision = Decision(a, m.actions[a], top, int(frame), "early")
        self._last = OnlineStep(log_likelihood=self.state.evidence.copy(), posterior=p,
                                state_posterior=p, map_state=a, novel=self._novel or self._scene_novel,
                                fired=fired, unknown_reason=self.unknown_reason)
        return self._last

    @property
    def _scene_novel(self) -> bool:
        return self.unknown_reason == NOVEL_SCENE

    def overlay(self, frame: np.ndarray) -> dict[str, np.ndarray] | None:
        """The two object masks (64 x 64) ``frame`` gives against this episode's background so
        far: ``change`` (against the first frame) and the polarity's running-extreme mask
        (``bright`` or ``dark``); None before the episode's first frame. Read-only: called by
        the daemon's preview thread while the pipeline steps (a mask a frame out of date)."""
        if self._first_frame is None:
            return None
        change, obj = self.tracker.mask_images(frame)
        return {"change": change, self.tracker.polarity: obj}

    def learning_data(self) -> dict[str, np.ndarray] | None:
        """``{"numbers": (T, d), "scene": (N_SCENE,)}``: this episode's read-out input at each
        step of the model's clock and its scene; None when not recording, empty, or longer
        than MAX_RECORD_FRAMES."""
        if not self._rec or len(self._rec) > MAX_RECORD_FRAMES:
            return None
        out = {"numbers": np.stack(self._rec)}
        if self.scene is not None:
            out["scene"] = self.scene.copy()
        return out

    def final(self, frame: int | None) -> EpisodeEnd | None:
        if self.state.t == 0 or self._last is None:
            return None
        # In a novel scene the read-out's numbers are off by the scene, not the motion: its own
        # novelty says nothing more there, and the final answer still comes (docs/scene.md).
        # Elsewhere the answer is withheld when the episode was flagged and is, as a whole
        # (its running score at the end), still unlike the training episodes: a few strange
        # frames stop early decisions, not the final answer.
        if self._novel and not self._scene_novel and self._novelty > 1.0:
            return EpisodeEnd(Decision(-1, UNKNOWN, float(np.max(self._posterior)), int(frame or 0), "novel"),
                              self._last)
        a = int(np.argmax(self._posterior))
        return EpisodeEnd(Decision(a, self.model.actions[a], float(self._posterior[a]), int(frame or 0), "final"),
                          self._last)


class FlexMethodModel(MethodBase):
    """The fitted flex method.

    Parameters
    ----------
    config : FlexConfig; actions : A names; polarity : the mask polarity chosen;
    readout : fitted TimeReadout; rule : StoppingRule; meta : training metadata, with
    ``estimates`` (the cross-validated precision and earliness of the early decisions);
    scene : the known scenes (``flexstate.methods.flex.scene.SceneModel``), or None (a model file of
    before them: it never says novel_scene); scene_pending : (P, N_SCENE) scenes of episodes
    learnt on-line, known from the next ``refit`` on (with the read-out that learnt them).

    Example
    -------
    >>> rng = np.random.default_rng(0)
    >>> def episode(up):  # a bright square moving up or down on a dark field
    ...     f = np.full((24, 64, 64), 40, np.uint8)
    ...     for t in range(24):
    ...         y = 28 + (-t if up else t)
    ...         f[t, y:y + 8, 28:36] = 200
    ...     return f
    >>> seqs = [episode(i % 2 == 0) for i in range(12)]
    >>> labels = ["up" if i % 2 == 0 else "down" for i in range(12)]
    >>> m = FlexMethodModel.fit(seqs, labels, FlexConfig(stride=1, min_frames=4, n_folds=3,
    ...                                                  evidence_penalty=1.0))
    >>> m.classify_frames(episode(True)).action
    'up'
    """

    method = "flex"

    def __init__(self, *, config: FlexConfig, actions: Sequence[str], polarity: str,
                 readout: TimeReadout, rule: StoppingRule, meta: dict[str, Any] | None = None,
                 training: TrainingSet | None = None, scene: SceneModel | None = None,
                 scene_pending: np.ndarray | None = None) -> None:
        self.config = config
        self.actions = tuple(actions)
        self.polarity = polarity
        self.readout = readout
        self.rule = rule
        self.meta = dict(meta or {})
        self.training = training     # the episodes it was fitted on and learnt from, or None
        self.scene = scene
        self.scene_pending = (np.zeros((0, N_SCENE)) if scene_pending is None
                              else np.asarray(scene_pending, dtype=np.float64).reshape(-1, N_SCENE))

    # -- the Method interface -----------------------------------------------------------
    @property
    def model_id(self) -> str:
        h = hashlib.sha256()
        h.update(b"flex\0")
        cfg = self.config.to_dict()
        for name, old in LEGACY.items():    # a model of before a field keeps the id it had
            if cfg[name] == old:
                del cfg[name]
        h.update(repr(sorted(cfg.items())).encode())
        h.update("\0".join(self.actions).encode())
        h.update(self.polarity.encode())
        h.update(repr((self.rule.threshold, self.rule.k, self.rule.min_frames)).encode())
        for a in self.readout.to_arrays().values():
            h.update(np.ascontiguousarray(a).tobytes())
        if self.scene is not None:      # a model of before scenes keeps the id it had
            h.update(np.ascontiguousarray(self.scene.X_).tobytes())
        return h.hexdigest()[:12]

    def new_episode(self, seed: int | None = None, record: bool = False) -> FlexEpisode:
        """``seed`` is accepted for the interface; this method draws no random numbers.
        ``record`` keeps what learning needs of the episode (``learning_data``)."""
        return FlexEpisode(self, record)

    # -- on-line learning ---------------------------------------------------------------
    MIN_EPISODES = 2    # per action: the read-out's cross-validation needs two folds

    def training_shapes(self) -> dict[str, tuple[int, ...]]:
        d = self.readout.mu_.shape[1] if self.readout is not None else 32
        return {"numbers": (d,)}

    def learn(self, data: dict[str, np.ndarray], label: str, suspect: bool = False) -> FlexMethodModel:
        """A new model that keeps one more told episode. The read-out is discriminative (a
        logistic regression per time): nothing to add by counting, so the served read-out is
        the same (same ``model_id``) until ``refit``. This model is unchanged. ``suspect``
        flags an outcome the serving model contradicted (``learning.is_suspect``)."""
        ep = EpisodeData(label, {"numbers": np.asarray(data["numbers"], dtype=np.float64)}, online=True,
                         suspect=suspect, fitted=False)
        training = (self.training or TrainingSet()).added(ep)
        pending = self.scene_pending
        if self.scene is not None and data.get("scene") is not None:
            row = np.asarray(data["scene"], dtype=np.float64).reshape(1, N_SCENE)
            if np.all(np.isfinite(row)):
                pending = np.concatenate([pending, row])
        return FlexMethodModel(config=self.config, actions=self.actions, polarity=self.polarity,
                               readout=self.readout, rule=self.rule, meta=self.meta, training=training,
                               scene=self.scene, scene_pending=pending)

    def refit_actions(self) -> tuple[str, ...]:
        """The actions a refit would cover: every kept action with >= MIN_EPISODES episodes
        (a new action is held until it has them), the model's own first."""
        return refit_actions(self.actions, self.training, self.MIN_EPISODES)

    def refit(self) -> FlexMethodModel | None:
        """The read-out, calibration and stopping rule refitted from every kept episode of the
        actions ``refit_actions`` gives, with the model's polarity (what ``flexstate train``
        fits on the same episodes with that polarity). None when fewer than two actions
        qualify, or when it would be fitted on fewer episodes than the served read-out was
        (a model file written before episodes were kept: a refit on its on-line episodes
        alone would forget what it was trained on)."""
        actions = self.refit_actions()
        if len(actions) < 2:
            return None
        assert self.training is not None
        eps = [e for e in self.training.episodes if e.label in actions]
        # Only a file that keeps no offline episode can forget by refitting (with offline
        # ones kept, a capped on-line set is no reason to stop learning).
        if all(e.online for e in eps) and len(eps) < fitted_episodes(self.meta):
            return None
        y = np.array([actions.index(e.label) for e in eps])
        model = FlexMethodModel.fit_from_numbers({self.polarity: [e.arrays["numbers"] for e in eps]}, y,
                                                 self.config, actions=actions, meta=self.meta,
                                                 online=[e.online for e in eps])
        # Every kept episode stays, in the order told (episodes of actions still held wait for
        # a later refit; the order decides the folds of the next one, as it does offline),
        # flagged with whether this read-out was fitted on it.
        model.training = self.training.with_fitted([e.label in actions for e in self.training.episodes])
        # The scenes told on-line become known with the read-out refitted on their episodes.
        if self.scene is not None:
            model.scene = self.scene.added(self.scene_pending) if len(self.scene_pending) else self.scene
        model.meta = with_lineage(model.meta, self.model_id)
        model.meta["refits"] = int(self.meta.get("refits", 0)) + 1
        return model

    def answer_recorded(self, data: dict[str, np.ndarray]) -> tuple[str | None, float]:
        """The final answer (None: unknown) and its probability on a recorded episode's
        numbers, as the episode reader gives it (the raw numbers are each row's first
        columns; the velocities are recomputed)."""
        numbers = np.asarray(data["numbers"], dtype=np.float64)
        d0 = numbers.shape[1] // (1 + len(self.config.lags))
        reader = FlexEpisode(self)
        for t, row in enumerate(numbers):
            reader.step(row[:d0], t * self.stride)
        end = reader.final(len(numbers))
        d = None if end is None else end.decision
        if d is None or d.action == UNKNOWN:
            return None, 0.0 if d is None else float(d.probability)
        return d.action, float(d.probability)

    def cv_fit(self, training: TrainingSet) -> FlexMethodModel:
        """The read-out fitted on ``training`` alone, for the gate's cross-validation (one
        fold assignment: the gate compares two fittings, the served model keeps five)."""
        actions = refit_actions(self.actions, training, self.MIN_EPISODES)
        if len(actions) < 2:
            raise DatasetError(f"a fold keeps fewer than two actions with {self.MIN_EPISODES} episodes")
        eps = [e for e in training.episodes if e.label in actions]
        y = np.array([actions.index(e.label) for e in eps])
        return FlexMethodModel.fit_from_numbers({self.polarity: [e.arrays["numbers"] for e in eps]}, y,
                                                self.config.replace(cv_repeats=1), actions=actions)

    def classify_frames(self, frames: np.ndarray, frame_numbers: np.ndarray | None = None,
                        rng: Any = None) -> ClassifyResult:
        """Classify one sequence of already strided frames (T, H, W) uint8 (``rng`` is
        accepted for the paper method's signature; this method draws no random numbers)."""
        frames = check_frames(frames, self.frame_shape)
        if frame_numbers is None:
            frame_numbers = np.arange(len(frames)) * self.stride
        return run_episode(self.new_episode(), frames, np.asarray(frame_numbers), self.actions)

    # -- fitting ------------------------------------------------------------------------
    @classmethod
    def fit(cls, sequences: Sequence[np.ndarray], labels: Sequence[str], config: FlexConfig, *,
            actions: Sequence[str] | None = None, meta: dict[str, Any] | None = None,
            progress: Callable[[int], None] | None = None,
            groups: Sequence[str] | None = None) -> FlexMethodModel:
        """Fit on (strided) frame sequences (T_i, H, W) uint8 with one label each.
        ``groups``: each sequence's scene (lab setup) where the data names them; the early
        decisions' precision is then also estimated leaving one scene out
        (``meta["estimates"]["scenes"]``), else that the estimate holds for one scene."""
        if len(sequences) != len(labels):
            raise ValueError(f"{len(sequences)} sequences but {len(labels)} labels")
        actions = tuple(actions) if actions is not None else tuple(sorted(set(labels)))
        if len(actions) < 2:
            raise DatasetError(f"need at least two actions to tell apart, got {list(actions)}")
        y = np.array([actions.index(lab) for lab in labels])
        if np.bincount(y, minlength=len(actions)).min() < 2:
            raise DatasetError("every action needs at least two training sequences "
                               f"(have {dict(zip(actions, np.bincount(y, minlength=len(actions)).tolist(), strict=True))})")
        meta = dict(meta or {})
        if sequences:   # as classify.fit_model: frames of another size are refused later
            meta.setdefault("frame_shape", [int(s) for s in np.shape(sequences[0])[1:3]])
        polarities = POLARITIES if config.polarity == "auto" else (config.polarity,)
        numbers: dict[str, list[np.ndarray]] = {p: [] for p in polarities}
        scenes = []
        for s in sequences:
            s = check_frames(s, None, "training sequence")
            for p in polarities:
                numbers[p].append(velocity_features(sequence_silhouettes(s, p, config.mask_threshold), config.lags))
            scenes.append(first_frames_features(s))
            if progress:
                progress(1)
        feats = np.array(scenes)
        model = cls.fit_from_numbers(numbers, y, config, actions=actions, meta=meta, scenes=feats)
        if groups is not None and len(set(groups)) > 1:
            model.meta["estimates"]["scenes"] = leave_one_scene_out(numbers, y, list(groups), feats, config,
                                                                   actions)
        else:
            # One scene (or none named): what was estimated holds for that scene only.
            model.meta["estimates"]["scenes"] = {"n_scenes": 1, "named": groups is not None}
        return model

    @classmethod
    def fit_from_numbers(cls, numbers: dict[str, list[np.ndarray]], y: np.ndarray, config: FlexConfig,
                         *, actions: Sequence[str], meta: dict[str, Any] | None = None,
                         online: Sequence[bool] | None = None,
                         scenes: np.ndarray | None = None) -> FlexMethodModel:
        """Fit from per-polarity silhouette numbers with velocities (the evaluation protocol
        computes those once per sequence and refits only this per split). The model keeps
        the chosen polarity's numbers (``training``) to go on learning; ``online`` flags the
        episodes learnt while serving; ``scenes`` (N, N_SCENE), the episodes' scene features,
        become the known scenes (None: no scene check)."""
        best = None
        for pol, seqs in numbers.items():
            r = TimeReadout(n_actions=len(actions), C=config.C, half=config.half,
                            fit_every=config.fit_every, smooth=config.smooth, n_folds=config.n_folds,
                            evidence_penalty=config.evidence_penalty,
                            novelty_margin=config.novelty_margin, seed=config.seed,
                            n_repeats=config.cv_repeats).fit(seqs, y)
            P = r.oof_proba_
            ok = ~np.isnan(P[:, :, 0])
            idx = np.broadcast_to(r.oof_y_[:, None], ok.shape)
            ll = float(-np.log(np.clip(np.take_along_axis(np.nan_to_num(P), idx[..., None], 2)[..., 0],
                                       1e-12, 1))[ok].mean())
            if best is None or ll < best[0]:
                best = (ll, pol, r)
        assert best is not None
        _, pol, readout = best
        rule, est = StoppingRule.choose(readout.oof_proba_, readout.oof_y_, config.target_precision, k=config.k,
                                        min_frames=config.min_frames, repeats=config.cv_repeats)
        meta = dict(meta or {})
        est = {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in est.items()}
        est["target_precision"] = config.target_precision
        est["threshold"] = rule.threshold if rule.threshold <= 1 else None
        est["min_frames"] = rule.min_frames
        est["cv_log_loss"] = round(best[0], 4)
        meta["estimates"] = est
        flags = list(online) if online is not None else [False] * len(y)
        training = TrainingSet([EpisodeData(actions[int(c)], {"numbers": np.asarray(seq, dtype=np.float64)},
                                            bool(o))
                                for seq, c, o in zip(numbers[pol], y, flags, strict=True)])
        meta["fitted_episodes"] = len(y)
        scene = SceneModel().fit(scenes) if scenes is not None and len(scenes) else None
        return cls(config=config, actions=actions, polarity=pol, readout=readout, rule=rule, meta=meta,
                   training=training, scene=scene)

    # -- the model file -----------------------------------------------------------------
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        header = {"config": self.config.to_dict(), "polarity": self.polarity,
                  "rule": {"threshold": self.rule.threshold, "k": self.rule.k,
                           "min_frames": self.rule.min_frames}}
        arrays = self.readout.to_arrays()
        if self.scene is not None:
            arrays.update(self.scene.to_arrays())
            arrays["scene.pending"] = self.scene_pending
        return header, arrays

    @classmethod
    def from_arrays(cls, header: dict[str, Any], arrays: dict[str, np.ndarray], actions: Sequence[str],
                    meta: dict[str, Any]) -> FlexMethodModel:
        """The inverse of ``to_arrays`` (the kept training episodes are ``persist``'s)."""
        arrays = {k: v for k, v in arrays.items() if not k.startswith("train.")}
        config = FlexConfig.from_dict(header["config"])
        polarity = str(header["polarity"])
        if polarity not in POLARITIES:
            raise ValueError(f"polarity {polarity!r} is not one of {POLARITIES}")
        r = header["rule"]
        rule = StoppingRule(float(r["threshold"]), int(r["k"]), int(r["min_frames"]))
        readout = TimeReadout.from_arrays(arrays, len(actions))
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise ValueError(f"array {name!r} holds non-finite values")
        scene = SceneModel.from_arrays(arrays)      # None in a file of before scenes
        pending = arrays.get("scene.pending")
        if pending is not None and (pending.ndim != 2 or pending.shape[1] != N_SCENE):
            raise ValueError(f"array 'scene.pending' has shape {pending.shape}, need (P, {N_SCENE})")
        return cls(config=config, actions=actions, polarity=polarity, readout=readout, rule=rule, meta=meta,
                   scene=scene, scene_pending=pending)


def leave_one_scene_out(numbers: dict[str, list[np.ndarray]], y: np.ndarray, groups: Sequence[str],
                        scenes: np.ndarray, config: FlexConfig, actions: Sequence[str]) -> dict[str, Any]:
    """The early decisions' precision with each scene (lab setup) left out in turn: fitted on
    the other scenes' episodes (polarity, read-out, rule and known scenes, as ``train`` fits),
    then run on the left-out scene's episodes as the reader runs (its scene check included:
    an episode in a scene unlike the others gets no early decision, which counts as not
    fired). A scene whose others leave an action with fewer than two episodes is skipped.
    ``numbers``: per polarity, (T_i, d) numbers with velocities; ``scenes``: (N, N_SCENE)."""
    g = np.asarray(groups)
    per = []
    for name in sorted(set(groups)):
        test = np.flatnonzero(g == name)
        train = np.flatnonzero(g != name)
        counts = np.bincount(y[train], minlength=len(actions))
        if counts.min() < 2:
            per.append({"scene": name, "n": len(test), "skipped": "the other scenes hold fewer than two "
                        f"episodes of {actions[int(np.argmin(counts))]!r}"})
            continue
        m = FlexMethodModel.fit_from_numbers({p: [v[i] for i in train] for p, v in numbers.items()}, y[train],
                                             config, actions=actions, scenes=scenes[train])
        fired = right = novel = 0
        for i in test:
            x = numbers[m.polarity][i]
            d0 = x.shape[1] // (1 + len(config.lags))     # the numbers; the reader forms the velocities
            reader = m.new_episode()
            reader.see_scene(scenes[i])
            novel += reader.unknown_reason is not None
            for t in range(len(x)):
                reader.step(x[t, :d0], t * m.stride)
                if reader.decision is not None:
                    break
            if reader.decision is not None:
                fired += 1
                right += reader.decision.action_index == int(y[i])
        per.append({"scene": name, "n": len(test), "fired": fired, "right": right, "novel_scene": novel})
    return pool_scene_outcomes(per)


def pool_scene_outcomes(per: list[dict[str, Any]]) -> dict[str, Any]:
    """The left-out scenes' outcomes pooled: precision = right / fired over every scene that
    was not skipped (with its exact 95 % interval), the share fired, the episodes refused
    as a novel scene, and the worst scene's precision among those that fired."""
    done = [p for p in per if "skipped" not in p]
    n = sum(p["n"] for p in done)
    fired = sum(p["fired"] for p in done)
    right = sum(p["right"] for p in done)
    lo, hi = clopper_pearson(right, fired)
    worst = [p["right"] / p["fired"] for p in done if p["fired"]]
    return {"n_scenes": len(per), "left_out": len(done), "n": n, "n_fired": fired, "right": right,
            "precision": right / fired if fired else None, "precision_low": lo, "precision_high": hi,
            "fired": fired / n if n else 0.0, "novel_scene": sum(p["novel_scene"] for p in done),
            "worst_scene_precision": min(worst) if worst else None, "per_scene": per}


def describe_scenes(model: FlexMethodModel) -> str:
    """One line for ``train`` and ``info``: what the precision estimate holds for, across
    scenes, and the scene check."""
    est = (model.meta.get("estimates") or {}).get("scenes") or {}
    known = ("no scene check (a model file of before it)" if model.scene is None else
             f"{len(model.scene.X_)} known scenes; an episode whose first frame lies beyond "
             f"{model.scene.threshold_:.2f} of the nearest gets no early decision ({NOVEL_SCENE})")
    if not est:
        return ("scenes: not recorded (a model file of before scenes): its precision was estimated over "
                f"the episodes it was trained on; {known}")
    if est.get("n_scenes", 1) <= 1:
        return ("scenes: the training data is one scene (no DATA/<scene>/<action>/ folders or manifest "
                f"'scene' field): the estimated precision holds for that scene only; {known}")
    if not est.get("left_out"):
        return f"scenes: {est['n_scenes']}, none could be left out (too few episodes per action); {known}"
    prec = "none fired" if est["precision"] is None else (
        f"right {est['right']}/{est['n_fired']} ({est['precision']:.2f}, 95% CI {est['precision_low']:.2f}-"
        f"{est['precision_high']:.2f}; worst scene {est['worst_scene_precision']:.2f})")
    return (f"scenes: {est['n_scenes']}; leaving one scene out, early decisions {prec}, fired on "
            f"{est['fired']:.0%}, {est['novel_scene']} of {est['n']} refused as a novel scene; {known}")
