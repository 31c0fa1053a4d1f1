"""d3rlpy's DiscreteCQL on the package's bags: the offline-RL library users know, as one more
learner row of the study (``cq2l reproduce``), trained on the same transitions, selected by the
same offline criteria and played on the same episodes.

d3rlpy is an optional peer (``pip install -r requirements-d3rlpy.txt``, torch on the CPU);
nothing imports this module unless the study asks for the ``d3rlpy_cql`` learner. Torch runs
on one thread, like every other run of the study.
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.data.dataset import Transitions

#: How to install the peer, for the reason printed when it is missing.
INSTALL = "pip install -r requirements-d3rlpy.txt (d3rlpy with torch on the CPU)"


def _import_d3rlpy() -> Any:
    """``d3rlpy``, imported without the notice its ``gym`` dependency prints on import."""
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        import d3rlpy
    return d3rlpy


def unavailable() -> str | None:
    """Why the peer cannot run here (``None`` when d3rlpy and torch are installed). Looks them
    up without importing them: a study forks its workers after asking, and torch is better
    started in the process that uses it.
    """
    import importlib.util

    for name in ("torch", "d3rlpy"):
        if importlib.util.find_spec(name) is None:
            return f"{name} is not installed: {INSTALL}"
    return None


def _quiet_torch() -> None:
    """One torch thread (as every run of the study has one BLAS thread), and d3rlpy's
    per-epoch log lines off (warnings stay).
    """
    import structlog
    import torch

    _import_d3rlpy()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass


def to_mdp_dataset(data: Transitions, n_actions: int) -> Any:
    """``data`` as a d3rlpy ``MDPDataset``: episodes end at ``terminated`` (terminal) or
    ``truncated`` (timeout); a trailing unfinished episode ends as a timeout.
    """
    from d3rlpy.constants import ActionSpace
    from d3rlpy.dataset import MDPDataset

    terminals = data.terminated.astype(np.float32)
    timeouts = (data.truncated & ~data.terminated).astype(np.float32)
    if len(data) and not (terminals[-1] or timeouts[-1]):
        timeouts[-1] = 1.0
    return MDPDataset(
        observations=data.obs.astype(np.float32), actions=data.actions.astype(np.int64),
        rewards=data.rewards.astype(np.float32), terminals=terminals, timeouts=timeouts,
        action_space=ActionSpace.DISCRETE, action_size=n_actions,
    )


def q_values_of(algo: Any, n_actions: int) -> Callable[[np.ndarray], np.ndarray]:
    """Q-values ``(B, D) -> (B, A)`` of a d3rlpy Q-learning algorithm."""
    def q_values(obs: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(obs, dtype=np.float32))
        return np.stack([algo.predict_value(x, np.full(len(x), a, dtype=np.int64)) for a in range(n_actions)], axis=1)

    return q_values


def load_q_values(path: str | Path, n_actions: int) -> Callable[[np.ndarray], np.ndarray]:
    """The Q-values of a model saved by ``train``."""
    _quiet_torch()
    import d3rlpy

    return q_values_of(d3rlpy.load_learnable(str(path), device="cpu:0"), n_actions)


def train(
    data: Transitions,
    n_actions: int,
    seed: int,
    steps: int,
    alpha: float,
    out: Path,
    every: int,
    candidate_steps: set[int],
    on_epoch: Callable[[int, Callable[[np.ndarray], np.ndarray]], None] | None = None,
    gamma: float = 0.99,
) -> list[tuple[int, Path]]:
    """Train ``DiscreteCQL`` (d3rlpy's defaults but ``alpha`` and ``gamma``) for ``steps``
    updates; every ``every`` updates call ``on_epoch(updates, q_values)`` (the study's
    validation curve) and save the model at each of ``candidate_steps`` as
    ``out/candidates/d3rlpy_<updates>.d3``. Returns ``[(updates, path)]`` in order.
    """
    _quiet_torch()
    import d3rlpy
    from d3rlpy.logging import NoopAdapterFactory

    d3rlpy.seed(seed)
    dataset = to_mdp_dataset(data, n_actions)
    algo = d3rlpy.algos.DiscreteCQLConfig(alpha=alpha, gamma=gamma).create(device="cpu:0")
    folder = out / "candidates"
    folder.mkdir(parents=True, exist_ok=True)
    saved: list[tuple[int, Path]] = []

    def epoch_callback(model: Any, epoch: int, total_step: int) -> None:
        if on_epoch is not None:
            on_epoch(total_step, q_values_of(model, n_actions))
        if total_step in candidate_steps:
            path = folder / f"d3rlpy_{total_step}.d3"
            model.save(str(path))
            saved.append((total_step, path))

    algo.fit(dataset, n_steps=steps, n_steps_per_epoch=every, show_progress=False, save_interval=10**9,
             logger_adapter=NoopAdapterFactory(), epoch_callback=epoch_callback)
    return saved
