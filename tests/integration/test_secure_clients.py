"""Clients through the secured router with a role config that may not do their job say so at
start, in one line, instead of failing in silence: `record` with a role that may not receive
frames recorded 0 frames and exited 0; `replay` with one that may not publish frames said "no
daemon listens" after its timeout. Real processes: `flexstate keys`, `flexstate router` with
router.json5 (no daemon: the clients stop before they would look for one)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from router_helpers import flexstate_cli, start_router

from flexstate_clients.zenoh_args import free_port
from synth import ellipse_sequence, write_video

PREFIX = "fclients"


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("secure-clients")
    port = free_port()
    made = flexstate_cli("keys", str(tmp / "keys"), "--router", f"tls/127.0.0.1:{port}", "--prefix", PREFIX)
    assert made.returncode == 0, made.stderr
    router = start_router(tmp, "--zenoh-config", str(tmp / "keys" / "router.json5"), port=port)
    try:
        yield tmp / "keys"
    finally:
        assert router.stop() == 0, router.log()[-3000:]


def _one_error_line(r) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_record_with_a_role_that_may_not_receive_frames_says_so(keys_dir: Path, tmp_path: Path) -> None:
    for role in ("viewer", "replay"):
        r = flexstate_cli("record", "-o", str(tmp_path / role), "--prefix", PREFIX,
                          "--zenoh-config", str(keys_dir / f"{role}.json5"), "--duration", "1")
        assert r.returncode == 2, r.stderr
        line = _one_error_line(r)
        assert line.startswith("flexstate record: error: ") and f"the {role}'s configuration" in line, line
        assert "do not let it receive frames (only the daemon may)" in line, line
        assert not (tmp_path / role).exists()      # nothing written: it never started


def test_replay_with_a_role_that_may_not_publish_frames_says_so(keys_dir: Path, tmp_path: Path) -> None:
    video = write_video(tmp_path / "w.avi", ellipse_sequence("widen", 5, seed=3))
    r = flexstate_cli("replay", str(video), "--prefix", PREFIX, "--zenoh-config", str(keys_dir / "viewer.json5"),
                      "--connect-timeout", "2")
    assert r.returncode == 2, r.stderr
    line = _one_error_line(r)
    assert line.startswith("flexstate replay: error: ") and "the viewer's configuration" in line, line
    assert "do not let it publish frames (only the camera and replay may)" in line and "replay.json5" in line, line
    assert "no daemon" not in line
    # The camera's may publish frames but not read the daemon's answers the report needs.
    r = flexstate_cli("replay", str(video), "--prefix", PREFIX, "--zenoh-config", str(keys_dir / "camera.json5"),
                      "--connect-timeout", "2")
    assert r.returncode == 2 and "the camera's configuration" in _one_error_line(r), r.stderr
    # The replay role's own config passes the check: no daemon here, so it says that.
    r = flexstate_cli("replay", str(video), "--prefix", PREFIX, "--zenoh-config", str(keys_dir / "replay.json5"),
                      "--connect-timeout", "1")
    assert r.returncode == 3 and "no daemon listens for frames" in r.stderr, r.stderr
