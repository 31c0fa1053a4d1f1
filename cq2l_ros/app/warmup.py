"""Compile the simulator's kernels once, ahead of any run (``cq2l warmup``).

It lives above the core because it drives the learners and the stacked update: the quantum
backend itself imports nothing above ``cq2l_ros.quantum``.
"""

from __future__ import annotations

import time

from cq2l_ros.quantum.backend import kernels, selected_backend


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
