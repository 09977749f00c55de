"""Shared test setup: makes ``tests/synth.py`` and ``tests/daemon_helpers.py`` importable from
every test folder, and the real daemon's fixtures (any test folder may start one):
``tiny_model_path``, ``daemon_factory``, ``daemon``. The helpers live in ``daemon_helpers``
(a uniquely named module: ``import conftest`` is ambiguous with several conftest.py files)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from daemon_helpers import DaemonProc, start_daemon, train_tiny_model  # noqa: E402


@pytest.fixture(scope="session")
def tiny_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny synthetic model (trained once per test session, about 2 s)."""
    path = tmp_path_factory.mktemp("models") / "tiny.flexmodel"
    train_tiny_model(path)
    return path


@pytest.fixture
def daemon_factory(tmp_path: Path, tiny_model_path: Path) -> Iterator[Callable[..., DaemonProc]]:
    started: list[DaemonProc] = []

    def factory(*args: str, model_path: Path | None = None, **kw: Any) -> DaemonProc:
        d = start_daemon(tmp_path, model_path or tiny_model_path, *args, **kw)
        started.append(d)
        return d

    yield factory
    for d in started:
        d.stop()


@pytest.fixture
def daemon(daemon_factory: Callable[..., DaemonProc]) -> DaemonProc:
    """The daemon on Zenoh frames with control-message episodes and the tiny model."""
    return daemon_factory()

