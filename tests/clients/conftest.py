"""Fixtures for the client tests: a free loopback endpoint and the stand-in daemon on it (the
real daemon's fixtures, for the tests that can use it, are in tests/conftest.py).

Helpers live in ``standin_daemon`` (import them from there, not from ``conftest``: with
several conftest.py files in the suite, ``import conftest`` may find another one).
"""

from __future__ import annotations

import pytest
from standin_daemon import StandInDaemon, free_endpoint


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture
def standin(endpoint: str):
    with StandInDaemon(endpoint) as daemon:
        yield daemon
