"""Which implementation the hot paths run: compiled numba kernels, or plain numpy.

numba is optional (``pip install flexstate[fast]``). Without it, every hot path runs its
numpy version, which gives the same results (see each function's docstring for where "the
same" means bit for bit and where it means a stated tolerance). With numba installed the
kernels in ``flexstate._kernels`` are used unless ``set_backend("numpy")`` says otherwise;
the ``flexstate`` command line sets it from ``FLEXSTATE_BACKEND`` (the core reads no
environment).

The kernels are compiled on first use (about a second each, cached on disk next to the
module when the folder is writable); ``warm_up()`` compiles them all up front, which a
daemon should do before it takes frames.
"""

from __future__ import annotations

from types import ModuleType

__all__ = ["BACKENDS", "backend", "kernels", "numba_available", "set_backend", "warm_up"]

BACKENDS = ("auto", "numba", "numpy")
_choice = "auto"
_kernels: ModuleType | None = None
_resolved = False


def numba_available() -> bool:
    """True when numba can be imported (whatever backend is chosen)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def set_backend(choice: str) -> str:
    """Switch the hot paths: ``"auto"`` (numba if installed, the default), ``"numba"``
    (ImportError without it) or ``"numpy"``. Returns the previous choice. Filters made
    before keep the implementation they chose (``hmm.ForwardFilter``)."""
    global _choice, _resolved, _kernels
    if choice not in BACKENDS:
        raise ValueError(f"backend {choice!r}: choose one of {', '.join(BACKENDS)}")
    previous = _choice
    _choice, _resolved, _kernels = choice, False, None
    kernels()
    return previous


def kernels() -> ModuleType | None:
    """The compiled-kernel module, or None when the numpy versions are to be used."""
    global _kernels, _resolved
    if _resolved:
        return _kernels
    k = None
    if _choice != "numpy":
        try:
            from flexstate import _kernels as k
        except ImportError:
            if _choice == "numba":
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
