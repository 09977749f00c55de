"""Default models shipped with flexstate: ``<name>.flexmodel`` (data only) + ``<name>.md`` card."""

from __future__ import annotations

from pathlib import Path

from flexstate.errors import FlexstateError

__all__ = ["ZOO_DIR", "available", "default_model_path"]

ZOO_DIR = Path(__file__).resolve().parent


def available() -> list[str]:
    return sorted(p.stem for p in ZOO_DIR.glob("*.flexmodel"))


def default_model_path(name: str = "dynamic") -> Path:
    """Path of a shipped model; FlexstateError naming the alternatives if it is not there."""
    path = ZOO_DIR / f"{name}.flexmodel"
    if not path.is_file():
        raise FlexstateError(
            f"no shipped model named {name!r} (available: {available() or 'none'}); "
            "train one with `flexstate train DATA -o MODEL` and pass --model MODEL")
    return path
