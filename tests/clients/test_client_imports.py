"""The clients import without OpenCV or scikit-learn (they run on machines without them)."""

from __future__ import annotations

import subprocess
import sys

import pytest

MODULES = ["flexstate_clients.sub", "flexstate_clients.query", "flexstate_clients.replay",
           "flexstate_clients.demo", "flexstate_clients._session", "flexstate_clients._view",
           "flexstate_clients.wire", "flexstate_clients.zenoh_args", "flexstate_clients.record"]

# Poisoning sys.modules makes any `import cv2` / `import sklearn` raise ImportError.
POISON = """
import sys
for name in ("cv2", "sklearn"):
    sys.modules[name] = None
try:
    import cv2  # noqa
except ImportError:
    pass
else:
    raise SystemExit("poisoning did not work")
import importlib
for module in sys.argv[1:]:
    importlib.import_module(module)
    m = sys.modules[module]
    if hasattr(m, "add_arguments"):
        import argparse
        m.add_arguments(argparse.ArgumentParser())
# The poison entries themselves are None; anything else by those names got imported.
heavy = sorted(n for n, m in sys.modules.items() if m is not None
               and (n.split(".")[0] in ("cv2", "sklearn") or n in ("flexstate.io.data", "flexstate.methods.paper.classify")))
if heavy:
    raise SystemExit(f"heavy modules pulled in: {heavy}")
print("ok")
"""


def _run(modules: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", POISON, *modules], capture_output=True,
                          text=True, timeout=60)


def test_clients_import_without_opencv_or_sklearn() -> None:
    proc = _run(MODULES)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


@pytest.mark.parametrize("module", ["flexstate.io.data"])
def test_the_poison_catches_a_module_that_needs_opencv(module: str) -> None:
    # The check above could only pass vacuously if poisoning did nothing: show it bites.
    proc = _run([module])
    assert proc.returncode != 0
    assert "ImportError" in proc.stderr or "ModuleNotFoundError" in proc.stderr
