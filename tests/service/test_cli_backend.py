"""FLEXSTATE_BACKEND is read by the command line, once; the learning core reads no environment."""

import os
import subprocess
import sys

import pytest

from flexstate import accel
from flexstate.io.zoo import default_model_path
from flexstate_service.cli import set_backend_from_env


def _run(code_or_args, env_value, module=False):
    env = {**os.environ, "FLEXSTATE_BACKEND": env_value}
    cmd = ([sys.executable, "-m", "flexstate_service.cli", *code_or_args] if module
           else [sys.executable, "-c", code_or_args])
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)


def test_the_cli_sets_the_backend_from_the_environment(monkeypatch):
    previous = accel.set_backend("auto")
    try:
        monkeypatch.setenv("FLEXSTATE_BACKEND", "numpy")
        set_backend_from_env()
        assert accel.backend() == "numpy"
    finally:
        accel.set_backend(previous)


def test_a_bad_backend_is_one_clear_line():
    proc = _run(["info", str(default_model_path("dynamic"))], "fortran", module=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("flexstate info: error: FLEXSTATE_BACKEND='fortran': choose one "
                                   "of auto, numba, numpy")


def test_the_core_ignores_the_environment():
    if not accel.numba_available():
        pytest.skip("numba not installed (the optional 'fast' extra)")
    proc = _run("from flexstate import accel; print(accel.backend())", "numpy")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("numba ")
