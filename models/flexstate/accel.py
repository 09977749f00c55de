"""Which implementation the hot paths run: compiled numba kernels, or plain numpy.

numba is optional (``pip install flexstate[fast]``). Without it, every hot path runs its
numpy version, which is the default and gives the same results (see each function's
docstring for where "the same" means bit for bit and where it means a stated tolerance).
With numba installed the kernels in ``flexstate._kernels`` are used; set
``FLEXSTATE_BACKEND=numpy`` to force the numpy versions anyway (benchmarks, debugging).

The kernels are compiled on first use (about a second each, cached on disk next to the
module when the folder is writable); ``warm_up()`` compiles them all up front, which a
daemon should do before it takes frames.
"""

from __future__ import annotations

import os
from types import ModuleType

__all__ = ["backend", "kernels", "numba_available", "set_backend", "warm_up"]

_ENV = "FLEXSTATE_BACKEND"
_CHOICES = ("auto", "numba", "numpy")
_choice: str | None = None          # None: read the environment on first use
_kernels: ModuleType | None = None
_resolved = False


def numba_available() -> bool:
    """True when numba can be imported (whatever ``FLEXSTATE_BACKEND`` says)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def set_backend(choice: str) -> str:
    """Switch the hot paths: ``"auto"`` (numba if installed), ``"numba"`` (ImportError
    without it) or ``"numpy"``. Returns the previous choice. For benchmarks and tests that
    compare the two in one process; the default comes from ``FLEXSTATE_BACKEND``."""
    global _choice, _resolved, _kernels
    if choice not in _CHOICES:
        raise ValueError(f"backend {choice!r}: choose one of {', '.join(_CHOICES)}")
    previous = _current_choice()
    _choice, _resolved, _kernels = choice, False, None
    kernels()
    return previous


def _current_choice() -> str:
    if _choice is not None:
        return _choice
    env = os.environ.get(_ENV, "auto").strip().lower() or "auto"
    if env not in _CHOICES:
        raise ValueError(f"{_ENV}={env!r}: choose one of {', '.join(_CHOICES)}")
    return env


def kernels() -> ModuleType | None:
    """The compiled-kernel module, or None when the numpy versions are to be used."""
    global _kernels, _resolved
    if _resolved:
        return _kernels
    choice = _current_choice()
    k = None
    if choice != "numpy":
        try:
            from flexstate import _kernels as k
        except ImportError:
            if choice == "numba":
                raise
            k = None
    _kernels, _resolved = k, True
    return _kernels


def backend() -> str:
    """``"numba <version>"`` or ``"numpy"``: what the hot paths run on."""
    k = kernels()
    return f"numba {k.numba_version}" if k is not None else "numpy"


def warm_up() -> str:
    """Compile every kernel now (no-op on numpy); returns ``backend()``."""
    k = kernels()
    if k is not None:
        k.warm_up()
    return backend()
