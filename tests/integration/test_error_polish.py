"""Errors in the user's words, once each, in the order things happen (real processes)."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from daemon_helpers import interruptible, wait_until

from flexstate_service.cli import main


def test_a_missing_video_is_named_once(capsys, tiny_model_path: Path) -> None:
    assert main(["classify", str(tiny_model_path), "nosuch.avi"]) == 1
    err = capsys.readouterr().err
    # Before: "nosuch.avi: nosuch.avi: no such video file or frame folder".
    assert "flexstate classify: nosuch.avi: no such video file or frame folder" in err
    assert err.count("nosuch.avi") == 1, err


@pytest.mark.parametrize(("flags", "said"), [
    (["--target-precision", "1.5"], "--target-precision 1.5: must be in [0.5, 1)"),
    (["--stride", "0"], "--stride 0: must be >= 1"),
    (["--method", "paper", "-K", "1"], "--shapemes/-K 1: need at least 2 shapemes"),
])
def test_a_bad_flag_is_named_as_typed_before_any_video_is_read(capsys, tmp_path: Path, flags, said) -> None:
    # The data folder does not exist: the flag is checked first.
    assert main(["train", str(tmp_path / "absent"), "-o", str(tmp_path / "m.flexmodel"), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"flexstate train: error: {said}"     # before: target_precision=1.5, stride=0


def _serve(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "flexstate_service.serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=interruptible)


def test_a_port_in_use_is_said_before_any_warm_up(tiny_model_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = _serve("--model", str(tiny_model_path), "--listen", f"tcp/127.0.0.1:{port}")
        _, err = proc.communicate(timeout=60)
    lines = err.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, err      # before: warmed_up, then the error
    assert "cannot open the Zenoh session" in lines[0] and "Address already in use" in lines[0]


def test_the_serving_line_names_the_endpoint_and_a_missing_camera_leaks_no_opencv_warning(
        tiny_model_path: Path, tmp_path: Path) -> None:
    from flexstate_clients.zenoh_args import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "serve.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "flexstate_service.serve", "--model", str(tiny_model_path),
                                 "--listen", endpoint, "--source", "camera:97", "--preview-hz", "0"],
                                stdout=fh, stderr=subprocess.STDOUT, preexec_fn=interruptible)
        try:
            wait_until(lambda: "retries=2" in log.read_text(), 60, "the camera source to fail twice")
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
    text = log.read_text()
    serving = [line for line in text.splitlines() if "event=serving" in line]
    assert len(serving) == 1 and f"listen={endpoint}" in serving[0], text
    assert "cannot open camera 97" in text
    assert "WARN" not in text and "VIDEOIO" not in text, text       # OpenCV's own lines


@pytest.mark.parametrize(("flags", "said"), [
    (["--stride", "0"], "--stride 0: must be >= 1"),
    (["--ring", "0"], "--ring 0: must be in 1..65536"),
])
def test_serve_names_a_bad_flag_as_typed(capsys, flags, said) -> None:
    assert main(["serve", *flags]) == 2
    assert capsys.readouterr().err.strip() == f"flexstate serve: error: {said}"   # before: stride=0, ring_capacity=0


def test_serve_names_a_bad_file_value_by_the_files_key(capsys, tmp_path: Path) -> None:
    toml = tmp_path / "serve.toml"
    toml.write_text(f'learn_to = "{tmp_path / "absent" / "m.flexmodel"}"\n')
    assert main(["serve", "--config", str(toml)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"flexstate serve: error: {toml}: learn_to = ") and "--learn-to" not in err   # before: a flag
