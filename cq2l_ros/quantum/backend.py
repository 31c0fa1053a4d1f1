"""Which simulator backend the quantum circuits use: the one place that decides.

``numba`` (compiled kernels, ``kernels.py``) when numba is installed, else ``numpy`` (the
dependency-free reference path). The environment variable ``CQ2L_BACKEND`` forces one:
``numpy`` always works; ``numba`` without numba installed is an error. Unset or ``auto``
picks as above.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

BACKEND_VARIABLE = "CQ2L_BACKEND"
BACKENDS = ("numba", "numpy")

_loaded: dict[str, ModuleType] = {}
_checked: dict[str, bool] = {}


def numba_available() -> bool:
    """True when numba imports (an installed numba that does not fit this numpy fails here)."""
    if "numba_available" not in _checked:
        try:
            import numba  # noqa: F401
        except ImportError:
            _checked["numba_available"] = False
        else:
            _checked["numba_available"] = True
    return _checked["numba_available"]


def selected_backend(requested: str | None = None) -> str:
    """The backend to use: ``requested`` if given, else ``$CQ2L_BACKEND``, else the best
    available. ``ValueError`` for an unknown name or ``numba`` when it is not installed.
    """
    name = (requested if requested is not None else os.environ.get(BACKEND_VARIABLE, "")).strip().lower()
    if name in ("", "auto"):
        return "numba" if numba_available() else "numpy"
    if name not in BACKENDS:
        raise ValueError(f"{BACKEND_VARIABLE} must be one of auto, {', '.join(BACKENDS)}; got {name!r}")
    if name == "numba" and not numba_available():
        raise ValueError(f"{BACKEND_VARIABLE}=numba but numba is not installed (pip install numba)")
    return name


def kernels() -> ModuleType:
    """The compiled kernels module (imports numba; compiled or loaded from its cache on first use)."""
    if "numba" not in _loaded:
        _loaded["numba"] = importlib.import_module("cq2l_ros.quantum.kernels")
    return _loaded["numba"]


def raised_by_interrupt(err: BaseException) -> bool:
    """True for the ``SystemError`` a compiled kernel raises when Ctrl-C (SIGINT) lands inside
    it: Python's handler raises ``KeyboardInterrupt`` while numba boxes the result, and the
    call fails with "returned a result with an exception set", the interrupt as its cause
    (through one such ``SystemError`` per compiled frame it unwinds). Callers treat it as the
    interrupt it is.
    """
    seen = 0
    link: BaseException | None = err
    while isinstance(link, SystemError) and seen < 100:
        link, seen = link.__cause__, seen + 1
    return seen > 0 and isinstance(link, KeyboardInterrupt)


def forget_caught_interrupt() -> None:
    """Let a process that has handled Ctrl-C end with the exit code it returns.

    CPython marks a ``KeyboardInterrupt`` that leaves an ``exec`` or ``eval`` of a string (numba
    builds its wrappers that way while it compiles or loads a kernel) as unhandled, even when a
    caller catches it; after a normal shutdown the interpreter then ends the process by raising
    SIGINT again (exit status -2, or 130 in a shell, with no message). Each string it runs
    clears that mark first: call this once an interrupt has been handled.
    """
    exec("")  # noqa: S102 - an empty module: the mark is cleared, nothing runs

