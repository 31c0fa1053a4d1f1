"""Writes test/data/reference_updates.json: parameters after 12 CQ2L / VQ-DQN updates per
environment circuit and encoding, computed by the numpy core before the compiled kernels
existed (commit 240313a). test_kernels checks that both backends still reproduce them, to a
tolerance derived from rounding (the file holds the bits of one CPU's BLAS; another CPU's
kernels round differently, and Adam amplifies the last bits).

    CQ2L_BACKEND=numpy .venv/bin/python benchmarks/make_reference_updates.py
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.bench import random_batch
from cq2l_ros.learners import Learner, make_config

CASES = [(env, enc, name) for env in ("CartPole-v0", "Acrobot-v1", "MountainCar-v0")
         for enc in ("linear", "arctan") for name in ("cq2l", "vqdqn")]
UPDATES = 12
BATCH = 16

#: Changes a step's gradients before Adam applies them (``{name: array} -> {name: array}``).
GradientChange = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


def reference_learner(env_id: str, encoding: str, learner: str, change_gradients: GradientChange | None = None,
                      **overrides: Any) -> Learner:
    """The learner of one case after ``UPDATES`` updates on seeded synthetic batches.

    ``change_gradients`` (for the tests' rounding analysis) sees and may alter each step's
    gradients; ``overrides`` are further ``make_config`` settings.
    """
    trained = Learner(make_config(learner, env_id=env_id, encoding=encoding, seed=3, **overrides))
    if change_gradients is not None:
        for optimizer in trained.optimizers.values():
            step = optimizer.step
            optimizer.step = lambda grads, lr_scale=1.0, step=step: step(change_gradients(grads), lr_scale)
    rng = np.random.default_rng(5)
    for _ in range(UPDATES):
        trained.update(random_batch(env_id, BATCH, rng))
    return trained


def main() -> None:
    """Write the reference file."""
    out = {}
    for case in CASES:
        trained = reference_learner(*case)
        out["/".join(case)] = {n: {k: v.tolist() for k, v in q.params.items()} for n, q in trained.networks.items()}
    Path(__file__).resolve().parents[1].joinpath("test/data/reference_updates.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main()
