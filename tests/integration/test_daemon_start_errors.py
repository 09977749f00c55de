"""What stops ``flexstate serve`` before it serves says so in one line: exit 2, no traceback
(a bad config value, a port in use, a missing file source); and ``status`` shows the Zenoh
endpoints the daemon really uses."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flexstate_clients.zenoh_args import free_port


def _serve(model: Path, *args: str, cwd: Path | None = None) -> tuple[int, list[str]]:
    """Run the daemon to its exit (it must exit by itself); its return code and stderr lines."""
    port = free_port()
    cmd = [sys.executable, "-m", "flexstate_service.serve", "--model", str(model),
           "--listen", f"tcp/127.0.0.1:{port}", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=90, cwd=cwd)
    return out.returncode, out.stderr.splitlines()


def _one_error_line(lines: list[str]) -> str:
    assert not any("Traceback" in line for line in lines), "\n".join(lines)
    errors = [line for line in lines if line.startswith("flexstate serve: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], "\n".join(lines)
    return errors[0]


def test_a_bad_seed_flag_is_one_line_at_start(tiny_model_path: Path) -> None:
    # Before: accepted, and the daemon died with a ValueError at the first episode.
    rc, lines = _serve(tiny_model_path, "--seed", "-1")
    assert rc == 2
    assert "--seed -1: " in _one_error_line(lines)     # the flag as typed


def test_a_bad_value_in_the_config_file_is_one_line_at_start(tiny_model_path: Path, tmp_path: Path) -> None:
    toml = tmp_path / "serve.toml"
    toml.write_text('seed = "x"\n')
    rc, lines = _serve(tiny_model_path, "--config", str(toml))
    assert rc == 2
    line = _one_error_line(lines)
    assert f"{toml}: seed = 'x': " in line              # the file's key, not a flag


def test_an_events_model_refuses_a_stride_at_start() -> None:
    """The shipped static model reads every frame (method events): --stride 3 would count its
    still runs in the wrong unit, so the daemon says so and does not start."""
    from flexstate.io.zoo import default_model_path

    rc, lines = _serve(default_model_path("static"), "--stride", "3")
    assert rc == 2
    line = _one_error_line(lines)
    assert "method events" in line and "drop --stride" in line


def test_a_port_in_use_is_one_line(tiny_model_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rc, lines = _serve(tiny_model_path, "--listen", f"tcp/127.0.0.1:{port}")
    assert rc == 2
    line = _one_error_line(lines)
    assert "cannot open the Zenoh session" in line and "Address already in use" in line
    assert ".rs:" not in line   # no Rust source locations


def test_a_missing_file_source_is_an_error_at_start(tiny_model_path: Path, tmp_path: Path) -> None:
    """As the README says: a file: path that is not there at start is a typo, not a source
    to wait for (a camera that cannot be opened is retried)."""
    rc, lines = _serve(tiny_model_path, "--source", f"file:{tmp_path / 'nope.avi'}")
    assert rc == 2
    assert "no such video file or frame folder" in _one_error_line(lines)


@pytest.mark.parametrize("how", ["flag", "file"])
def test_status_shows_the_endpoints_in_use(daemon_factory, tmp_path: Path, how: str) -> None:
    if how == "flag":
        d = daemon_factory()             # start_daemon passes --listen
    else:
        # The [zenoh] table of a config file, given no -l: its listen shows (the helper's
        # --listen then wins; both are what the session uses).
        toml = tmp_path / "serve.toml"
        toml.write_text('[zenoh]\nmode = "peer"\n')
        d = daemon_factory("--config", str(toml))
    with d.session() as s:
        cfg = d.status(s)["config"]
    assert cfg["zenoh_listen"] == [d.endpoint]
    assert cfg["zenoh_mode"] == "peer" and cfg["zenoh_connect"] == []
