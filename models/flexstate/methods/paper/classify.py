"""The fitted pipeline (frames -> emissions -> per-action HMMs), its online read-out and the
early-decision rule (the baselines it is compared with: ``flexstate.methods.paper.baselines``).

``fit_model`` trains from frames; ``fit_from_features`` from cached shape contexts (the
evaluation protocol computes those once and refits everything else per split).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexstate.config import DecisionConfig, ModelConfig
from flexstate.learning import (
    MAX_RECORD_FRAMES,
    EpisodeData,
    TrainingSet,
    fitted_episodes,
    order_actions,
    with_lineage,
)
from flexstate.methods.method import (
    ClassifyResult,
    Decision,
    EpisodeEnd,
    MethodBase,
    OnlineStep,
    check_frames,
    run_episode,
)
from flexstate.methods.paper.features import frame_features
from flexstate.methods.paper.hmm import (
    ForwardFilter,
    sample_states,
    start_distribution,
    transition_counts,
    transition_matrix,
)
from flexstate.methods.paper.shapemes import ShapemeCodebook, shapeme_histograms
from flexstate.methods.paper.states import StateSpace
from flexstate.methods.stopping import Streak

__all__ = [
    "SequenceFeatures",
    "Decision",
    "EarlyDecision",
    "ClassifyResult",
    "PaperModel",
    "extract_features",
    "hard_states",
    "fit_codebook",
    "fit_from_features",
    "fit_from_histograms",
    "fit_model",
]


@dataclass
class SequenceFeatures:
    """The split-independent part of one sequence: shape contexts of its (strided) frames.

    descriptors : (T, M, D) float32; missing : (T,) bool; frame_numbers : (T,) source indices
    """

    descriptors: np.ndarray
    missing: np.ndarray
    frame_numbers: np.ndarray


class EarlyDecision:
    """Fires once when one action's posterior stays >= threshold for k consecutive processed
    frames, counting from the first frame, and not before ``min_frames`` processed frames."""

    def __init__(self, config: DecisionConfig, actions: Sequence[str]) -> None:
        self.config = config
        self.actions = tuple(actions)
        self.reset()

    def reset(self) -> None:
        self.decision: Decision | None = None
        self.n_seen = 0
        self._streak = Streak()

    def update(self, posterior: np.ndarray, frame: int) -> Decision | None:
        """Feed the posterior after one processed frame; returns the Decision when it fires."""
        self.n_seen += 1
        if self.decision is not None:
            return None
        a = int(np.argmax(posterior))
        p = float(posterior[a])
        run = self._streak.update(a, p >= self.config.threshold)
        if self.n_seen >= self.config.min_frames and run >= self.config.k:
            self.decision = Decision(a, self.actions[a], p, int(frame))
            return self.decision
        return None


class PaperEpisode:
    """One episode of the paper's method behind the ``EpisodeReader`` interface: its own
    random generator (seeded by the model's seed, so an episode's key points do not depend
    on what came before it), the forward filter and the early-decision rule."""

    def __init__(self, model: PaperModel, seed: int | None = None, record: bool = False) -> None:
        self.model = model
        self.rng = np.random.default_rng(model.config.seed if seed is None else seed)
        self.filter = model.new_filter()
        self.rule = model.new_decision_rule()
        self._last: Any = None
        # For on-line learning: the shapeme histograms and missing flags of the processed
        # frames (what learning needs of an episode, a few hundred bytes a frame).
        self._rec: list[tuple[np.ndarray, np.ndarray]] | None = [] if record else None
        self._rec_n = 0
        self.unknown_reason: str | None = None      # the paper's method always answers early if it can
        self._last_step: OnlineStep | None = None

    @property
    def decision(self) -> Decision | None:
        return self.rule.decision

    def evidence(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sh, missing = self.model.shapeme_histograms(frames, self.rng)
        if self._rec is not None:
            self._rec_n += len(sh)
            if self._rec_n <= MAX_RECORD_FRAMES:
                self._rec.append((sh, np.array(missing, dtype=bool)))
        return self.model.log_emissions_from_sh(sh), missing

    def learning_data(self) -> dict[str, np.ndarray] | None:
        """The episode as learning needs it: ``{"sh": (T, K), "missing": (T,)}`` of the frames
        given to ``evidence``; None when not recording, no frame came, or the episode was
        longer than MAX_RECORD_FRAMES."""
        if not self._rec or self._rec_n > MAX_RECORD_FRAMES:
            return None
        return {"sh": np.concatenate([r[0] for r in self._rec]),
                "missing": np.concatenate([r[1] for r in self._rec])}

    def step(self, evidence: np.ndarray | None, frame: int) -> OnlineStep:
        st = self.filter.step(evidence)
        self._last = st
        fired = self.rule.update(st.posterior, frame)
        self._last_step = OnlineStep(st.log_likelihood, st.posterior, st.state_posterior, st.map_state,
                                     False, fired)
        return self._last_step

    def final(self, frame: int | None) -> EpisodeEnd | None:
        if self._last is None or self._last_step is None:
            return None
        # The paper's class: argmax of the per-action likelihood (= of the posterior).
        a = int(np.argmax(self._last.log_likelihood))
        return EpisodeEnd(Decision(a, self.model.actions[a], float(self._last.posterior[a]), int(frame or 0), "final"),
                          self._last_step)


class PaperModel(MethodBase):
    """A fitted flexstate model: everything the daemon needs, as plain arrays.

    Attributes
    ----------
    config : ModelConfig
    actions : tuple of str, length A
    shapemes : (K, D) codebook
    state_space : StateSpace (PCA + GMM)
    startprob : (A, R); transmat : (A, R, R); counts : (A, R, R) raw transition counts
    meta : dict, training metadata (data path, counts, date, library versions, frame_shape)
    training : TrainingSet or None, the shapeme histograms of the episodes it learnt from
        (None: a model file written before they were kept)
    """

    method = "paper"

    def __init__(self, *, config: ModelConfig, actions: Sequence[str], shapemes: np.ndarray,
                 state_space: StateSpace, startprob: np.ndarray, transmat: np.ndarray,
                 counts: np.ndarray, meta: dict[str, Any] | None = None,
                 training: TrainingSet | None = None) -> None:
        self.config = config
        self.actions = tuple(actions)
        self.shapemes = np.asarray(shapemes, dtype=np.float32)
        self.state_space = state_space
        self.startprob = np.asarray(startprob, dtype=np.float64)
        self.transmat = np.asarray(transmat, dtype=np.float64)
        self.counts = np.asarray(counts, dtype=np.float64)
        self.meta = dict(meta or {})
        self.training = training

    @property
    def n_states(self) -> int:
        return self.state_space.n_states

    def new_episode(self, seed: int | None = None, record: bool = False) -> PaperEpisode:
        """A fresh episode; ``record`` keeps what learning needs of it (``learning_data``)."""
        return PaperEpisode(self, seed, record)

    def training_shapes(self) -> dict[str, tuple[int, ...]]:
        return {"sh": (len(self.shapemes),), "missing": ()}

    # -- on-line learning (docs/learning.md) ---------------------------------------------
    def episode_states(self, data: dict[str, np.ndarray]) -> np.ndarray:
        """Hard states (T,) of a recorded episode under this model's state space (-1 missing)."""
        return hard_states(self.state_space, data["sh"], np.asarray(data["missing"], bool))

    def learn(self, data: dict[str, np.ndarray], label: str, suspect: bool = False) -> PaperModel:
        """A new model: this one plus the transition counts of one told episode, counted as
        offline training counts them (``transition_counts`` of its hard states under the
        state space, held fixed). A label the model does not know starts a new action from
        this episode (uniform start, its counts, the pseudo-count). This model is unchanged.
        A ``suspect`` outcome (the serving model contradicted it, ``learning.is_suspect``) is
        kept, not counted: only a refit, which the gate judges, can learn it."""
        if suspect:
            kept = EpisodeData(label, {"sh": np.asarray(data["sh"]), "missing": np.asarray(data["missing"], bool)},
                               online=True, suspect=True, fitted=False)
            return PaperModel(config=self.config, actions=self.actions, shapemes=self.shapemes,
                             state_space=self.state_space, startprob=self.startprob, transmat=self.transmat,
                             counts=self.counts, meta=self.meta,
                             training=(self.training or TrainingSet()).added(kept))
        states = self.episode_states(data)
        R = self.n_states
        add = transition_counts([states], R)
        actions = order_actions(self.actions, [label])
        counts = np.zeros((len(actions), R, R))
        counts[:len(self.actions)] = self.counts
        a = actions.index(label)
        counts[a] += add
        startprob = np.full((len(actions), R), 1.0 / R)
        startprob[:len(self.actions)] = self.startprob
        if a == len(self.actions):
            startprob[a] = start_distribution([states], R, learned=self.config.learned_prior,
                                              pseudo_count=self.config.pseudo_count)
        training = (self.training or TrainingSet()).added(
            EpisodeData(label, {"sh": np.asarray(data["sh"]), "missing": np.asarray(data["missing"], bool)},
                        online=True))
        return PaperModel(config=self.config, actions=actions, shapemes=self.shapemes,
                         state_space=self.state_space, startprob=startprob,
                         transmat=transition_matrix(counts, self.config.pseudo_count), counts=counts,
                         meta=with_lineage(self.meta, self.model_id), training=training)

    def refit(self) -> PaperModel | None:
        """The whole model refitted from every kept episode (PCA + GMM + counts; the shapeme
        codebook is kept: refitting it needs the shape contexts, which are not kept). None
        when the model keeps fewer episodes than it was fitted on (a model file written
        before episodes were kept: a refit on its on-line episodes alone would forget)."""
        t = self.training
        # Only a file that keeps no offline episode can forget by refitting.
        if t is None or not len(t) or (all(e.online for e in t.episodes) and len(t) < fitted_episodes(self.meta)):
            return None
        labels = t.labels()
        model = fit_from_histograms(t.arrays_of("sh"), t.arrays_of("missing"), labels, self.config,
                                    shapemes=self.shapemes, actions=order_actions(self.actions, labels),
                                    meta=self.meta, online=[e.online for e in t.episodes])
        model.training = t.with_fitted([True] * len(t))     # the same episodes, in the same order
        model.meta = with_lineage(model.meta, self.model_id)
        model.meta["refits"] = int(self.meta.get("refits", 0)) + 1
        return model

    def refit_actions(self) -> tuple[str, ...]:
        """The paper's ``learn`` adds a new action at once (its counts need no minimum)."""
        return self.actions

    # -- the model file ------------------------------------------------------------------
    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(header, arrays) of the model file: the config, the codebook, the state space
        (PCA + GMM) and the HMMs."""
        ss = self.state_space
        return {"config": self.config.to_dict()}, {
            "shapemes": self.shapemes, "pca_mean": ss.pca_mean_, "pca_components": ss.pca_components_,
            "gmm_weights": ss.weights_, "gmm_means": ss.means_, "gmm_covariances": ss.covariances_,
            "startprob": self.startprob, "transmat": self.transmat, "transition_counts": self.counts,
        }

    @classmethod
    def from_arrays(cls, header: dict[str, Any], arrays: dict[str, np.ndarray], actions: Sequence[str],
                    meta: dict[str, Any]) -> PaperModel:
        """The model from ``to_arrays``' header and arrays, every shape checked against the config."""
        config = ModelConfig.from_dict(header["config"])
        K, D, Q, R, A = (config.n_shapemes, config.features.n_bins, config.n_components,
                         config.n_states, len(actions))
        expected = {"shapemes": (K, D), "pca_mean": (K,), "pca_components": (Q, K),
                    "gmm_weights": (R,), "gmm_means": (R, Q), "gmm_covariances": (R, Q, Q),
                    "startprob": (A, R), "transmat": (A, R, R), "transition_counts": (A, R, R)}
        for name, shape in expected.items():
            if name not in arrays:
                raise ValueError(f"array {name!r} is missing")
            if arrays[name].shape != shape:
                raise ValueError(f"array {name!r} has shape {arrays[name].shape}, the config needs {shape}")
            if not np.all(np.isfinite(arrays[name])):
                raise ValueError(f"array {name!r} holds non-finite values")
        ss = StateSpace(n_components=Q, n_states=R).set_params_from_arrays(
            arrays["pca_mean"], arrays["pca_components"], arrays["gmm_weights"], arrays["gmm_means"],
            arrays["gmm_covariances"])
        return cls(config=config, actions=actions, shapemes=arrays["shapemes"], state_space=ss,
                   startprob=arrays["startprob"], transmat=arrays["transmat"],
                   counts=arrays["transition_counts"], meta=meta)

    def answer_recorded(self, data: dict[str, np.ndarray]) -> tuple[str | None, float]:
        """The final answer and its posterior on a recorded episode's shapeme histograms."""
        reader = PaperEpisode(self)
        ev = self.log_emissions_from_sh(np.asarray(data["sh"]))
        missing = np.asarray(data["missing"], bool)
        for j, m in enumerate(missing):
            reader.step(None if m else ev[j], j)
        end = reader.final(len(missing))
        d = None if end is None else end.decision
        return (None, 0.0) if d is None else (d.action, float(d.probability))

    def cv_fit(self, training: TrainingSet) -> PaperModel:
        """The counts (the supervised part) from ``training`` alone, for the gate's
        cross-validation; the state space (fitted without labels) is held."""
        R = self.n_states
        states = [self.episode_states(e.arrays) for e in training.episodes]
        labels = training.labels()
        counts = np.zeros((len(self.actions), R, R))
        startprob = np.full((len(self.actions), R), 1.0 / R)
        for a, name in enumerate(self.actions):
            seqs = [s for s, lab in zip(states, labels, strict=True) if lab == name]
            if seqs:
                counts[a] = transition_counts(seqs, R)
                startprob[a] = start_distribution(seqs, R, learned=self.config.learned_prior,
                                                  pseudo_count=self.config.pseudo_count)
        return PaperModel(config=self.config, actions=self.actions, shapemes=self.shapemes,
                         state_space=self.state_space, startprob=startprob,
                         transmat=transition_matrix(counts, self.config.pseudo_count), counts=counts, meta={})

    @property
    def model_id(self) -> str:
        """A short content hash of the fitted arrays and config (stable across save/load)."""
        h = hashlib.sha256()
        h.update(repr(sorted(self.config.to_dict().items())).encode())
        h.update("\0".join(self.actions).encode())
        for a in (self.shapemes, self.state_space.means_, self.state_space.covariances_,
                  self.state_space.weights_, self.transmat, self.startprob):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:12]

    # -- per-frame hot path -------------------------------------------------------------
    def shapeme_histograms(self, frames: np.ndarray, rng: np.random.Generator
                           ) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W) uint8 -> SH (B, K), missing (B,)."""
        desc, missing = frame_features(frames, self.config.features, rng)
        return shapeme_histograms(desc, self.shapemes), missing

    def frame_log_emissions(self, frames: np.ndarray, rng: np.random.Generator
                            ) -> tuple[np.ndarray, np.ndarray]:
        """(B, H, W) uint8 -> log O_i(x) (B, R) float64, missing (B,) bool."""
        return self._frame_log_emissions(check_frames(frames, self.frame_shape), rng)

    def _frame_log_emissions(self, frames: np.ndarray, rng: np.random.Generator
                             ) -> tuple[np.ndarray, np.ndarray]:
        sh, missing = self.shapeme_histograms(frames, rng)
        return self.log_emissions_from_sh(sh), missing

    def log_emissions_from_sh(self, sh: np.ndarray) -> np.ndarray:
        return self.state_space.log_emission(sh, include_weights=self.config.emission_weights)

    def new_filter(self) -> ForwardFilter:
        return ForwardFilter(self.startprob, self.transmat)

    def new_decision_rule(self) -> EarlyDecision:
        return EarlyDecision(self.config.decision, self.actions)

    # -- whole sequences ------------------------------------------------------------------
    def classify_emissions(self, log_em: np.ndarray, missing: np.ndarray,
                           frame_numbers: np.ndarray | None = None) -> ClassifyResult:
        """Run the online filter and the early-decision rule over one sequence."""
        T = len(log_em)
        if frame_numbers is None:
            frame_numbers = np.arange(T) * self.config.stride
        filt, rule = self.new_filter(), self.new_decision_rule()
        trace = np.empty((T, len(self.actions)))
        step = None
        for t in range(T):
            step = filt.step(None if missing[t] else log_em[t])
            trace[t] = step.posterior
            rule.update(step.posterior, int(frame_numbers[t]))
        if step is None:
            raise ValueError("cannot classify an empty sequence")
        a = int(np.argmax(step.log_likelihood))
        return ClassifyResult(
            action=self.actions[a],
            posterior={n: float(p) for n, p in zip(self.actions, step.posterior, strict=True)},
            log_likelihood=step.log_likelihood, decision=rule.decision, trace=trace,
            frame_numbers=np.asarray(frame_numbers))

    def classify_features(self, features: SequenceFeatures) -> ClassifyResult:
        """Classify one sequence from its cached shape contexts."""
        sh = shapeme_histograms(features.descriptors, self.shapemes)
        return self.classify_emissions(self.log_emissions_from_sh(sh), features.missing,
                                       features.frame_numbers)

    def classify_frames(self, frames: np.ndarray, frame_numbers: np.ndarray | None = None,
                        rng: np.random.Generator | None = None) -> ClassifyResult:
        """Classify one sequence of already strided frames (T, H, W) uint8: the same answer
        alone, in any batch and in the daemon (each sequence draws its key points from a
        generator seeded by the model's seed, as the daemon seeds each episode)."""
        frames = check_frames(frames, self.frame_shape)
        if frame_numbers is None:
            frame_numbers = np.arange(len(frames)) * self.config.stride
        if rng is None:
            return run_episode(self.new_episode(), frames, np.asarray(frame_numbers), self.actions)
        log_em, missing = self._frame_log_emissions(frames, rng)
        return self.classify_emissions(log_em, missing, frame_numbers)

    # -- generative use -------------------------------------------------------------------
    def sample(self, action: str, n_steps: int, rng: np.random.Generator
               ) -> tuple[np.ndarray, np.ndarray]:
        """Synthesise a state sequence (n_steps,) and PCA-space emissions (n_steps, Q)."""
        a = self.actions.index(action)
        states = sample_states(self.startprob[a], self.transmat[a], n_steps, rng)
        return states, self.state_space.sample_emissions(states, rng)


def extract_features(sequences: Sequence[np.ndarray], config: ModelConfig, *,
                     frame_numbers: Sequence[np.ndarray] | None = None,
                     progress: Callable[[int], None] | None = None) -> list[SequenceFeatures]:
    """Shape contexts of every (strided) frame of every sequence, seeded by ``config.seed``."""
    rng = np.random.default_rng(config.seed)
    out = []
    for i, frames in enumerate(sequences):
        desc, missing = frame_features(frames, config.features, rng)
        fn = (np.asarray(frame_numbers[i]) if frame_numbers is not None
              else np.arange(len(frames)) * config.stride)
        out.append(SequenceFeatures(desc, missing, fn))
        if progress:
            progress(1)
    return out


def hard_states(state_space: StateSpace, sh: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """Hard state per frame (argmax_i pi_i N(x | mu_i, Sigma_i)); -1 for missing frames."""
    s = state_space.predict(sh)
    s[missing] = -1
    return s


def fit_codebook(features: Sequence[SequenceFeatures], config: ModelConfig) -> np.ndarray:
    """k-means shapemes (K, D) over the shape contexts of all non-missing training frames."""
    D = features[0].descriptors.shape[2]
    all_desc = np.concatenate([f.descriptors[~f.missing].reshape(-1, D) for f in features])
    codebook = ShapemeCodebook(n_shapemes=config.n_shapemes, kmeans=config.kmeans,
                               max_samples=config.kmeans_max_samples, seed=config.seed)
    return codebook.fit(all_desc).shapemes_


def fit_from_features(features: Sequence[SequenceFeatures], labels: Sequence[str],
                      config: ModelConfig, *, actions: Sequence[str] | None = None,
                      meta: dict[str, Any] | None = None,
                      shapemes: np.ndarray | None = None) -> PaperModel:
    """Shapemes -> SH -> PCA + GMM -> counted HMM transitions, from cached shape contexts.

    ``shapemes`` (K, D) reuses a codebook fitted on the same training sequences (the
    evaluation grid refits only what depends on R and Q).
    """
    if len(features) != len(labels):
        raise ValueError(f"{len(features)} sequences but {len(labels)} labels")
    if shapemes is None:
        shapemes = fit_codebook(features, config)
    sh = [shapeme_histograms(f.descriptors, shapemes) for f in features]
    return fit_from_histograms(sh, [f.missing for f in features], labels, config, shapemes=shapemes,
                               actions=actions, meta=meta)


def fit_from_histograms(sh: Sequence[np.ndarray], missing: Sequence[np.ndarray], labels: Sequence[str],
                        config: ModelConfig, *, shapemes: np.ndarray, actions: Sequence[str] | None = None,
                        meta: dict[str, Any] | None = None,
                        online: Sequence[bool] | None = None) -> PaperModel:
    """PCA + GMM -> counted HMM transitions from per-sequence shapeme histograms (T_i, K) and
    missing flags (T_i,); the model keeps them (``training``) to go on learning."""
    if not (len(sh) == len(missing) == len(labels)):
        raise ValueError(f"{len(sh)} sequences but {len(labels)} labels")
    actions = tuple(actions) if actions is not None else tuple(sorted(set(labels)))
    if len(actions) < 2:
        raise ValueError(f"need at least two actions to tell apart, got {list(actions)}")
    missing = [np.asarray(m, dtype=bool) for m in missing]
    state_space = StateSpace(n_components=config.n_components, n_states=config.n_states,
                             reg_covar=config.gmm_reg_covar, n_init=config.gmm_n_init,
                             seed=config.seed)
    state_space.fit(np.concatenate([h[~m] for h, m in zip(sh, missing, strict=True)]))
    states = [hard_states(state_space, h, m) for h, m in zip(sh, missing, strict=True)]
    R = config.n_states
    A = len(actions)
    counts = np.zeros((A, R, R))
    startprob = np.zeros((A, R))
    for a, name in enumerate(actions):
        seqs = [s for s, lab in zip(states, labels, strict=True) if lab == name]
        if not seqs:
            raise ValueError(f"action {name!r} has no training sequence")
        counts[a] = transition_counts(seqs, R)
        startprob[a] = start_distribution(seqs, R, learned=config.learned_prior,
                                          pseudo_count=config.pseudo_count)
    transmat = transition_matrix(counts, config.pseudo_count)
    flags = list(online) if online is not None else [False] * len(labels)
    training = TrainingSet([EpisodeData(str(lab), {"sh": h, "missing": m}, bool(o))
                            for h, m, lab, o in zip(sh, missing, labels, flags, strict=True)])
    model = PaperModel(config=config, actions=actions, shapemes=shapemes,
                      state_space=state_space, startprob=startprob, transmat=transmat,
                      counts=counts, meta=meta, training=training)
    model.meta["fitted_episodes"] = len(labels)
    return model


def fit_model(sequences: Sequence[np.ndarray], labels: Sequence[str], config: ModelConfig, *,
              progress: Callable[[int], None] | None = None,
              meta: dict[str, Any] | None = None) -> PaperModel:
    """Fit the whole pipeline on (strided) frame sequences (T_i, H, W) uint8 with labels."""
    feats = extract_features(sequences, config, progress=progress)
    meta = dict(meta or {})
    if sequences:
        meta.setdefault("frame_shape", [int(s) for s in sequences[0].shape[1:3]])
    return fit_from_features(feats, labels, config, meta=meta)
