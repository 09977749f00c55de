"""Fixtures for the client tests: a free loopback endpoint and the stand-in daemon on it."""

from __future__ import annotations

import socket

import pytest
from standin_daemon import StandInDaemon


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture
def standin(endpoint: str):
    with StandInDaemon(endpoint) as daemon:
        yield daemon
