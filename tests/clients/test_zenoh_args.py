"""free_port: the port the demo and the tests give a daemon to listen on."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from flexstate_clients import zenoh_args
from flexstate_clients.zenoh_args import free_port


def _ephemeral_low() -> int:
    return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])


def test_free_port_is_bindable_and_outside_the_ephemeral_range() -> None:
    low = _ephemeral_low()
    for _ in range(20):
        port = free_port()
        assert 1024 < port < low
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", port))  # raises if it was not free


def test_free_port_skips_a_port_someone_holds(monkeypatch) -> None:
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", free_port()))
    held.listen()
    taken = held.getsockname()[1]
    other = free_port()
    # The first candidate tried is the held port: it must be passed over for the next one.
    monkeypatch.setattr(zenoh_args.random, "sample", lambda pool, k: [taken, other])
    try:
        assert free_port() == other
    finally:
        held.close()


def test_free_port_says_when_nothing_is_free(monkeypatch) -> None:
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", free_port()))
    taken = held.getsockname()[1]
    monkeypatch.setattr(zenoh_args.random, "sample", lambda pool, k: [taken])
    try:
        with pytest.raises(OSError, match="no free TCP port"):
            free_port()
    finally:
        held.close()
