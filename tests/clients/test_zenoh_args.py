"""free_port: the port the demo and the tests give a daemon to listen on; the Zenoh flags
refused in one line."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flexstate_clients import zenoh_args
from flexstate_clients.zenoh_args import free_port


def test_free_port_is_bindable_outside_the_ephemeral_range_and_never_twice() -> None:
    low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    ports = [free_port() for _ in range(50)]
    assert len(set(ports)) == len(ports)          # two daemons started back to back never share one
    for port in ports:
        assert 1024 < port < low or high < port < 65536
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", port))  # raises if it was not free


def test_free_port_skips_a_port_someone_holds(monkeypatch) -> None:
    held = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    held.bind(("127.0.0.1", free_port()))
    held.listen()
    taken = held.getsockname()[1]
    other = free_port()
    # The first candidate tried is the held port: it must be passed over for the next one.
    zenoh_args._handed_out.discard(other)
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


def test_free_port_on_ipv6_loopback() -> None:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
            s.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    port = free_port("[::1]")
    with socket.socket(socket.AF_INET6, socket.SOCK_STREAM) as s:
        s.bind(("::1", port))


# A bad Zenoh flag is the command line's one clear line (exit 2), never a traceback: the
# flags are checked as the session configuration is built.
BAD_FLAGS = [
    (["--cfg", "scouting/multicast/enabled:notjson"],
     "--cfg 'scouting/multicast/enabled:notjson': expected array, boolean, null, number, object, or string"),
    (["--cfg", "scouting/multicast/enabled"], "--cfg 'scouting/multicast/enabled': expected KEY:VALUE"),
    (["--cfg", "no/such/key:1"], "--cfg 'no/such/key:1': unknown key"),
    (["--connect", "nowhere"], "--connect nowhere: Endpoints must be of the form"),
]


@pytest.mark.parametrize("command", [["sub"], ["query", "status"], ["view", "--http", "127.0.0.1:0"]])
@pytest.mark.parametrize("flags, message", BAD_FLAGS)
def test_a_bad_zenoh_flag_is_one_clear_line(command, flags, message) -> None:
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", *command, *flags],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"flexstate {command[0]}: error: {message}"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_the_daemon_refuses_a_bad_cfg_in_one_line() -> None:
    from flexstate.io.zoo import default_model_path

    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", "serve", "--model",
                           str(default_model_path("dynamic")), "--cfg", "no/such/key:1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]     # after the daemon's own log lines
    assert last == "flexstate serve: error: Zenoh configuration: --cfg 'no/such/key:1': unknown key"
    assert "Traceback" not in proc.stderr
