"""One small error hierarchy. Messages say what was wrong, where, and what to do."""

from __future__ import annotations

__all__ = ["FlexstateError", "ConfigError", "DatasetError", "ModelFileError", "NotFittedError"]


class FlexstateError(Exception):
    """Root of every error flexstate raises on purpose."""


class ConfigError(FlexstateError, ValueError):
    """A configuration value is out of range or inconsistent."""


class DatasetError(FlexstateError, ValueError):
    """A dataset folder, video or frame folder cannot be used."""


class ModelFileError(FlexstateError, ValueError):
    """A model file is truncated, altered, foreign or of an unknown format version."""


class NotFittedError(FlexstateError, RuntimeError):
    """An estimator was used before ``fit``."""
