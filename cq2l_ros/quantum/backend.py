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
    while isinstance(err, SystemError) and seen < 100:
        err, seen = err.__cause__, seen + 1
    return seen > 0 and isinstance(err, KeyboardInterrupt)


def forget_caught_interrupt() -> None:
    """Let a process that has handled Ctrl-C end with the exit code it returns.

    CPython marks a ``KeyboardInterrupt`` that leaves an ``exec`` or ``eval`` of a string (numba
    builds its wrappers that way while it compiles or loads a kernel) as unhandled, even when a
    caller catches it; after a normal shutdown the interpreter then ends the process by raising
    SIGINT again (exit status -2, or 130 in a shell, with no message). Each string it runs
    clears that mark first: call this once an interrupt has been handled.
    """
    exec("")  # noqa: S102 - an empty module: the mark is cleared, nothing runs


def warmup() -> dict[str, float]:
    """Compile the kernels a training run, a sweep and a served policy use (or load them from
    numba's on-disk cache), so that no run pays the compile: call it once at install time.
    Returns the seconds each step took; ``{}`` when the compiled backend is not selected.

    The kernels are typed by their arguments' dtypes and dimensions only (the encoding is a
    flag), so one compile serves every circuit size and encoding; the tiny calls made here use
    a one-layer CartPole-v0 circuit.
    """
    if selected_backend() != "numba":
        return {}
    import time

    import numpy as np

    from cq2l_ros.data.dataset import Transitions
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.qfunctions import QuantumEnsemble
    from cq2l_ros.stacked import StackedLearner

    times: dict[str, float] = {}
    start = time.perf_counter()
    kernels()
    times["import"] = time.perf_counter() - start
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, 4))
    batch = Transitions(obs, np.zeros(2, dtype=np.int64), np.ones(2), obs[::-1].copy(), np.zeros(2, bool),
                        np.zeros(2, bool))
    double_q, target_net = (make_config(name, n_layers=1, batch_size=2) for name in ("cq2l", "cq2l_d"))
    learner = Learner(double_q)
    start = time.perf_counter()
    learner.update(batch)
    times["update (double Q)"] = time.perf_counter() - start
    start = time.perf_counter()
    Learner(target_net).update(batch)
    times["update (target network)"] = time.perf_counter() - start
    start = time.perf_counter()
    learner.act(obs[0])
    times["act"] = time.perf_counter() - start
    start = time.perf_counter()
    QuantumEnsemble([learner.networks["A"], learner.networks["B"]]).q_values(obs[0])
    times["serve"] = time.perf_counter() - start
    start = time.perf_counter()
    StackedLearner([Learner(double_q), Learner(target_net)]).update([batch, batch])
    times["stacked update"] = time.perf_counter() - start
    return times


if __name__ == "__main__":
    import json

    found = warmup()
    print(json.dumps({"backend": selected_backend(), "seconds": {k: round(v, 3) for k, v in found.items()},
                      "total_seconds": round(sum(found.values()), 3)}, indent=2))
