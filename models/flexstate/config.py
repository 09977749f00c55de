"""Configuration: frozen keyword-only dataclasses, validated on construction.

Defaults are the paper's (docs/method.md); two presets carry its two experiments.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from flexstate.errors import ConfigError

__all__ = [
    "FeatureConfig",
    "ModelConfig",
    "DecisionConfig",
    "PRESETS",
    "preset",
    "FlexConfig",
    "FLEX_PRESETS",
    "flex_preset",
]


def _check(cond: bool, name: str, value: Any, what: str) -> None:
    if not cond:
        raise ConfigError(f"{name}={value!r}: {what}")


@dataclass(frozen=True, kw_only=True)
class FeatureConfig:
    """Edges -> key points -> shape contexts (docs/method.md, steps 1-3).

    hysteresis=False is the paper's Canny *without* the hysteresis step: one threshold
    (``canny_high``) on the non-maximum-suppressed gradient. hysteresis=True is full Canny
    with ``canny_low`` < ``canny_high``.
    """

    n_keypoints: int = 128          # M
    n_r: int = 6                    # radial bins (log-spaced)
    n_theta: int = 10               # angular bins
    r_inner: float = 0.125          # inner ring radius, in units of the mean pairwise distance
    r_outer: float = 2.0            # outer ring radius; points beyond it are dropped
    canny_low: float = 50.0
    canny_high: float = 100.0
    hysteresis: bool = False
    blur_ksize: int = 5             # Gaussian pre-smoothing of Canny; 0 disables
    min_edge_points: int = 128      # fewer edge pixels -> the frame is *missing* evidence

    def __post_init__(self) -> None:
        _check(self.n_keypoints >= 2, "n_keypoints", self.n_keypoints, "need at least 2 key points")
        _check(self.n_r >= 1, "n_r", self.n_r, "need at least 1 radial bin")
        _check(self.n_theta >= 1, "n_theta", self.n_theta, "need at least 1 angular bin")
        _check(0 < self.r_inner < self.r_outer, "r_inner", self.r_inner, f"must be in (0, r_outer={self.r_outer})")
        _check(0 <= self.canny_low and 0 < self.canny_high, "canny_high", self.canny_high, "thresholds must be positive")
        _check(not self.hysteresis or self.canny_low <= self.canny_high, "canny_low", self.canny_low,
               "full Canny needs canny_low <= canny_high")
        _check(self.blur_ksize == 0 or (self.blur_ksize % 2 == 1 and self.blur_ksize >= 3), "blur_ksize",
               self.blur_ksize, "must be 0 (off) or an odd size >= 3")
        _check(self.min_edge_points >= 1, "min_edge_points", self.min_edge_points, "must be >= 1")

    @property
    def n_bins(self) -> int:
        return self.n_r * self.n_theta


@dataclass(frozen=True, kw_only=True)
class DecisionConfig:
    """The early-decision rule: an action's posterior >= threshold for k consecutive
    processed frames, not before min_frames processed frames."""

    threshold: float = 0.9
    k: int = 5
    min_frames: int = 10

    def __post_init__(self) -> None:
        _check(0.5 <= self.threshold <= 1.0, "threshold", self.threshold, "must be in [0.5, 1]")
        _check(self.k >= 1, "k", self.k, "must be >= 1")
        _check(self.min_frames >= 1, "min_frames", self.min_frames, "must be >= 1")


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Everything that shapes a fitted model. Defaults = the dynamic preset."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    stride: int = 3                 # use every stride-th source frame
    n_shapemes: int = 32            # K
    n_components: int = 5           # Q (PCA)
    n_states: int = 13              # R (GMM components = HMM states)
    pseudo_count: float = 0.1       # additive smoothing of transition counts; 0 = the paper's pure counts
    learned_prior: bool = False     # False: uniform q_a as in the paper; True: counted first states
    emission_weights: bool = True   # O_i(x) = pi_i N(x | mu_i, Sigma_i) (paper) vs N(x | mu_i, Sigma_i)
    kmeans: str = "minibatch"       # "minibatch" (MiniBatchKMeans) or "full" (KMeans, Lloyd)
    kmeans_max_samples: int = 200_000  # subsample of shape contexts the codebook is fitted on
    gmm_reg_covar: float = 1e-6
    gmm_n_init: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.features, FeatureConfig):
            raise ConfigError(f"features={self.features!r}: must be a FeatureConfig")
        if not isinstance(self.decision, DecisionConfig):
            raise ConfigError(f"decision={self.decision!r}: must be a DecisionConfig")
        _check(self.stride >= 1, "stride", self.stride, "must be >= 1")
        _check(self.n_shapemes >= 2, "n_shapemes", self.n_shapemes, "need at least 2 shapemes")
        _check(1 <= self.n_components <= self.n_shapemes, "n_components", self.n_components,
               f"must be in [1, n_shapemes={self.n_shapemes}]")
        _check(self.n_states >= 1, "n_states", self.n_states, "need at least 1 state")
        _check(self.pseudo_count >= 0, "pseudo_count", self.pseudo_count, "must be >= 0")
        _check(self.kmeans in ("minibatch", "full"), "kmeans", self.kmeans, "must be 'minibatch' or 'full'")
        _check(self.kmeans_max_samples >= self.n_shapemes, "kmeans_max_samples", self.kmeans_max_samples,
               "must be >= n_shapemes")
        _check(self.gmm_reg_covar >= 0, "gmm_reg_covar", self.gmm_reg_covar, "must be >= 0")
        _check(self.gmm_n_init >= 1, "gmm_n_init", self.gmm_n_init, "must be >= 1")

    def replace(self, **changes: Any) -> ModelConfig:
        """A copy with top-level or nested (``features__n_keypoints=...``) changes."""
        nested: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for key, value in changes.items():
            if "__" in key:
                section, name = key.split("__", 1)
                nested.setdefault(section, {})[name] = value
            else:
                top[key] = value
        for section, values in nested.items():
            top[section] = dataclasses.replace(top.get(section, getattr(self, section)), **values)
        return dataclasses.replace(self, **top)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        try:
            d = dict(d)
            features = FeatureConfig(**d.pop("features", {}))
            decision = DecisionConfig(**d.pop("decision", {}))
            return cls(features=features, decision=decision, **d)
        except TypeError as exc:
            raise ConfigError(f"unknown or missing configuration field: {exc}") from exc


# The paper's two experiments (docs/method.md, "Experiments and presets").
PRESETS: dict[str, ModelConfig] = {
    "dynamic": ModelConfig(
        stride=3, n_shapemes=32, n_states=13, n_components=5,
        features=FeatureConfig(n_keypoints=128, min_edge_points=128),
    ),
    "static": ModelConfig(
        stride=5, n_shapemes=32, n_states=11, n_components=7,
        features=FeatureConfig(n_keypoints=250, min_edge_points=250),
    ),
}


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"preset={name!r}: choose one of {sorted(PRESETS)}") from None


@dataclass(frozen=True, kw_only=True)
class FlexConfig:
    """flexstate's own method (flexstate.methods.flex.flexmethod): object masks, silhouette numbers, the
    calibrated read-out over time, the early-decision target, novelty. The defaults and what
    they were chosen on: docs/results.md, *Reading*."""

    stride: int = 3                 # use every stride-th source frame
    polarity: str = "auto"          # object brighter ("bright") or darker ("dark") than its
                                    # background; "auto": chosen by cross-validation
    mask_threshold: float = 12.0    # grey levels an object pixel differs by
    lags: tuple[int, ...] = (4, 12)  # each frame's numbers also as their change over these
                                    # many processed frames (velocities; older model files: (4,);
                                    # why two: docs/results.md, *Reading*)
    C: float = 1.0                  # inverse L2 penalty of the per-time logistic regressions
    half: int = 2                   # frames each side pooled into one time's regression
    fit_every: int = 4              # a regression every fit_every frames (the weights hold between)
    smooth: int = 5                 # moving average (frames) over the per-time parameters
    n_folds: int = 6                # cross-validation folds for weights, calibration, rule
    cv_repeats: int = 5             # ... repeated over this many fold assignments (older model
                                    # files: 1; one assignment's luck: docs/results.md, *Reading*)
    evidence_penalty: float = 6.0   # nats (x 0.5 log N) a time must gain to add evidence
    novelty_margin: float = 4.0     # novel: running feature deviation > margin x its training median
    target_precision: float = 0.9   # early decisions must be right this often (cross-validated)
    k: int = 3                      # frames the belief must hold above the threshold
    min_frames: int = 10            # no early decision before this many processed frames
    seed: int = 0

    def __post_init__(self) -> None:
        _check(self.stride >= 1, "stride", self.stride, "must be >= 1")
        _check(self.polarity in ("auto", "bright", "dark"), "polarity", self.polarity,
               "must be 'auto', 'bright' or 'dark'")
        _check(0 < self.mask_threshold < 255, "mask_threshold", self.mask_threshold, "must be in (0, 255)")
        _check(isinstance(self.lags, tuple) and len(self.lags) >= 1
               and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in self.lags)
               and len(set(self.lags)) == len(self.lags), "lags", self.lags,
               "must be distinct integers >= 1")
        _check(self.C > 0, "C", self.C, "must be > 0")
        _check(self.half >= 0, "half", self.half, "must be >= 0")
        _check(self.fit_every >= 1, "fit_every", self.fit_every, "must be >= 1")
        _check(self.smooth >= 1, "smooth", self.smooth, "must be >= 1")
        _check(self.n_folds >= 2, "n_folds", self.n_folds, "must be >= 2")
        _check(isinstance(self.cv_repeats, int) and not isinstance(self.cv_repeats, bool) and self.cv_repeats >= 1,
               "cv_repeats", self.cv_repeats, "must be an integer >= 1")
        _check(self.evidence_penalty >= 0, "evidence_penalty", self.evidence_penalty, "must be >= 0")
        _check(self.novelty_margin > 0, "novelty_margin", self.novelty_margin, "must be > 0")
        _check(0.5 <= self.target_precision < 1, "target_precision", self.target_precision,
               "must be in [0.5, 1)")
        _check(self.k >= 1, "k", self.k, "must be >= 1")
        _check(self.min_frames >= 1, "min_frames", self.min_frames, "must be >= 1")
        _check(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0,
               "seed", self.seed, "must be an integer >= 0")

    def replace(self, **changes: Any) -> FlexConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FlexConfig:
        try:
            # Files written before a field existed used its LEGACY value.
            d = {**LEGACY, **d}
            return cls(**{**d, "lags": tuple(d["lags"])})
        except TypeError as exc:
            raise ConfigError(f"unknown or missing configuration field: {exc}") from exc


# FlexConfig fields added after the first flex model files, and the value those files used
# (a model that has it keeps the model id it had: flexmethod.FlexMethodModel.model_id).
LEGACY: dict[str, Any] = {"lags": (4,), "cv_repeats": 1}

FLEX_PRESETS: dict[str, FlexConfig] = {
    "dynamic": FlexConfig(stride=3),
    "static": FlexConfig(stride=5),
}


def flex_preset(name: str) -> FlexConfig:
    try:
        return FLEX_PRESETS[name]
    except KeyError:
        raise ConfigError(f"preset={name!r}: choose one of {sorted(FLEX_PRESETS)}") from None
