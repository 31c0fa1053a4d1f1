"""Benchmarks of the core, with PennyLane default.qubit timed side by side when installed.

Every figure is a median over repeated blocks, measured in one process so ratios compare
like with like on a noisy machine. ``cq2l bench --help`` lists the options.
"""

from __future__ import annotations

import gc
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from cq2l_ros.data.dataset import Transitions
from cq2l_ros.envs import env_spec
from cq2l_ros.learners import Learner, make_config
from cq2l_ros.qfunctions import QuantumQ
from cq2l_ros.quantum.statevector import ring_pairs


def median_seconds(fn: Callable[[], Any], calls: int, repeats: int) -> float:
    """Median over ``repeats`` blocks of the mean time of one call in a block of ``calls``."""
    fn()  # warm caches and lazy imports
    blocks = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        blocks.append((time.perf_counter() - start) / calls)
    return float(np.median(blocks))


def random_batch(env_id: str, batch_size: int, rng: np.random.Generator) -> Transitions:
    """A synthetic batch of plausible transitions for timing."""
    spec = env_spec(env_id)
    obs = rng.normal(scale=0.5, size=(batch_size, spec.obs_dim))
    return Transitions(
        obs=obs,
        actions=rng.integers(0, spec.n_actions, size=batch_size),
        rewards=rng.normal(size=batch_size),
        next_obs=obs + rng.normal(scale=0.05, size=obs.shape),
        terminated=rng.random(batch_size) < 0.05,
        truncated=np.zeros(batch_size, dtype=bool),
    )


class PennyLaneCQ2L:
    """The same circuit and CQ2L update written as a PennyLane user would (autograd, backprop)."""

    def __init__(self, qf: QuantumQ, other: QuantumQ, alpha: float = 1.0, gamma: float = 0.99) -> None:
        import pennylane as qml
        from pennylane import numpy as pnp

        self.qml, self.pnp = qml, pnp
        circuit = qf.circuit
        n, layers = circuit.n_qubits, circuit.n_layers
        dev = qml.device("default.qubit", wires=n)

        def observable(wires):
            op = qml.PauliZ(wires[0])
            for w in wires[1:]:
                op = op @ qml.PauliZ(w)
            return op

        @qml.qnode(dev, interface="autograd", diff_method="backprop")
        def expectations(phi, lam, obs):
            for layer in range(layers):
                for q in range(n):
                    qml.RX(phi[layer, q, 0], wires=q)
                    qml.RY(phi[layer, q, 1], wires=q)
                    qml.RZ(phi[layer, q, 2], wires=q)
                for a, b in ring_pairs(n):
                    qml.CZ(wires=[a, b])
                for q in range(n):
                    qml.RX(lam[layer, q] * obs[:, q], wires=q)
            for q in range(n):
                qml.RX(phi[layers, q, 0], wires=q)
                qml.RY(phi[layers, q, 1], wires=q)
                qml.RZ(phi[layers, q, 2], wires=q)
            return [qml.expval(observable(w)) for w in circuit.observables]

        self._expectations = expectations
        self.params = [pnp.array(qf.params[k], requires_grad=True) for k in ("phi", "lam", "nu")]
        self.other = [pnp.array(other.params[k], requires_grad=False) for k in ("phi", "lam", "nu")]
        self.alpha, self.gamma = alpha, gamma
        self.rates = [0.001, 0.001, 0.1]
        self.m = [np.zeros_like(p) for p in self.params]
        self.v = [np.zeros_like(p) for p in self.params]
        self.t = 0

    def q_values(self, params, obs):
        """Q-values ``(B, A)``."""
        phi, lam, nu = params
        stacked = self.pnp.stack(self._expectations(phi, lam, obs))  # (A, B)
        return stacked.T * nu

    def update(self, batch: Transitions) -> None:
        """One CQ2L update of the first parameter set (Adam, same loss as ``Learner``)."""
        pnp = self.pnp
        q_next_x = np.asarray(self.q_values(self.params, batch.next_obs))
        q_next_y = np.asarray(self.q_values(self.other, batch.next_obs))
        best = np.argmax(q_next_x, axis=1)
        target = batch.rewards + self.gamma * (1 - batch.terminated) * q_next_y[np.arange(len(best)), best]
        onehot = np.eye(q_next_x.shape[1])[batch.actions]

        def loss(phi, lam, nu):
            q = self.q_values([phi, lam, nu], batch.obs)
            taken = pnp.sum(q * onehot, axis=1)
            td = taken - target
            abs_td = pnp.abs(td)
            hub = pnp.where(abs_td <= 1.0, 0.5 * td**2, abs_td - 0.5)
            lse = pnp.log(pnp.sum(pnp.exp(q), axis=1))
            return pnp.mean(hub) + self.alpha * pnp.mean(lse - taken)

        grads = self.qml.grad(loss, argnums=[0, 1, 2])(*self.params)
        self.t += 1
        for i, g in enumerate(grads):
            g = np.asarray(g)
            self.m[i] = 0.9 * self.m[i] + 0.1 * g
            self.v[i] = 0.999 * self.v[i] + 0.001 * g * g
            step = self.rates[i] * (self.m[i] / (1 - 0.9**self.t)) / (np.sqrt(self.v[i] / (1 - 0.999**self.t)) + 1e-8)
            self.params[i] = pnp.array(np.asarray(self.params[i]) - step, requires_grad=True)


def pennylane_available() -> bool:
    """True when PennyLane can be imported (the optional ``bench`` extra)."""
    try:
        import pennylane  # noqa: F401
    except ImportError:
        return False
    return True


def bench_env(
    env_id: str, rng: np.random.Generator, pennylane: bool, quick: bool, progress: Callable[[str], None]
) -> dict[str, Any]:
    """All timings for one environment's circuit."""
    learner = Learner(make_config("cq2l", env_id=env_id, seed=0))
    qf = learner.networks["A"]
    assert isinstance(qf, QuantumQ)
    scale = 0.2 if quick else 1.0
    obs1 = rng.normal(scale=0.5, size=qf.obs_dim)
    batch = random_batch(env_id, 16, rng)
    dq = rng.normal(size=(16, qf.n_actions))

    def fwd_grad() -> None:
        q, cache = qf.forward(batch.obs, keep=True)
        qf.backward(cache, dq)

    progress(f"{env_id}: inference")
    result: dict[str, Any] = {
        "env_id": env_id,
        "n_qubits": qf.circuit.n_qubits,
        "n_layers": qf.circuit.n_layers,
        "parameters": qf.num_parameters,
        "inference_us": 1e6 * median_seconds(lambda: qf.q_values(obs1), 200, max(5, int(41 * scale))),
    }
    from cq2l_ros.checkpoint import GreedyPolicy

    served = GreedyPolicy(learner.checkpoint(include_training_state=False))
    result["served_policy_inference_us"] = 1e6 * median_seconds(lambda: served.q_values(obs1), 200,
                                                                max(5, int(41 * scale)))
    progress(f"{env_id}: forward+gradient")
    result["forward_grad_b16_us"] = 1e6 * median_seconds(fwd_grad, 20, max(5, int(41 * scale)))
    progress(f"{env_id}: CQ2L update")
    result["update_us"] = 1e6 * median_seconds(lambda: learner.update(batch), 20, max(5, int(41 * scale)))
    if pennylane:
        progress(f"{env_id}: PennyLane default.qubit update (slow)")
        pl = PennyLaneCQ2L(learner.networks["A"].copy(), learner.networks["B"].copy())  # type: ignore[arg-type]
        ours = np.asarray(learner.networks["A"].q_values(batch.obs))
        theirs = np.asarray(pl.q_values([learner.networks["A"].params[k] for k in ("phi", "lam", "nu")], batch.obs))
        result["pennylane_max_abs_q_diff"] = float(np.max(np.abs(ours - theirs)))
        repeats = 3 if quick else 7
        result["pennylane_update_us"] = 1e6 * median_seconds(lambda: pl.update(batch), 1, repeats)
        # Ours again right after, so the ratio compares neighbouring measurements.
        again = 1e6 * median_seconds(lambda: learner.update(batch), 20, max(5, int(21 * scale)))
        result["update_us"] = float(np.median([result["update_us"], again]))
        result["speedup_vs_pennylane"] = result["pennylane_update_us"] / result["update_us"]
    return result


def memory_growth(calls: int, env_id: str = "CartPole-v0") -> dict[str, Any]:
    """Traced Python memory after 1,000 and after ``calls`` single-observation inferences."""
    qf = QuantumQ.for_env(env_id)
    obs = np.zeros(qf.obs_dim)
    for _ in range(1000):
        qf.q_values(obs)
    gc.collect()
    tracemalloc.start()
    for _ in range(1000):
        qf.q_values(obs)
    gc.collect()
    start = tracemalloc.get_traced_memory()[0]
    for i in range(calls):
        obs[0] = (i % 100) / 100.0
        qf.q_values(obs)
    gc.collect()
    end = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return {"calls": calls, "traced_bytes_start": start, "traced_bytes_end": end, "growth_bytes": end - start}


def bag_loading(rows: int = 100_000, repeats: int = 3) -> dict[str, Any]:
    """Transitions per second that ``read_bag`` loads, per storage, one transition per
    message (the natural stream from a robot) and 100 per message.
    """
    import tempfile
    from pathlib import Path

    from cq2l_ros.data.bags import read_bag, write_bag

    rng = np.random.default_rng(0)
    batch = random_batch("CartPole-v0", rows, rng)
    out: dict[str, Any] = {"rows": rows}
    with tempfile.TemporaryDirectory() as tmp:
        for storage in ("mcap", "sqlite3"):
            for per_message in (1, 100):
                path = write_bag(Path(tmp) / f"{storage}_{per_message}", batch, storage, {}, per_message)
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    read_bag(path, 4, 2)
                    times.append(time.perf_counter() - start)
                out[f"{storage}_{per_message}_per_message_rows_per_s"] = rows / float(np.median(times))
    return out


def run_bench(
    envs: list[str],
    pennylane: bool | None = None,
    quick: bool = False,
    memory_calls: int = 100_000,
    progress: Callable[[str], None] = lambda _msg: None,
) -> dict[str, Any]:
    """The whole benchmark; ``pennylane=None`` uses PennyLane when it is installed."""
    use_pl = pennylane_available() if pennylane is None else pennylane
    if use_pl and not pennylane_available():
        raise RuntimeError("PennyLane is not installed: pip install -r requirements-bench.txt")
    rng = np.random.default_rng(0)
    report: dict[str, Any] = {"pennylane": use_pl, "envs": [bench_env(e, rng, use_pl, quick, progress) for e in envs]}
    if memory_calls:
        progress(f"memory over {memory_calls} inferences")
        report["memory"] = memory_growth(memory_calls)
    progress("bag loading")
    report["loading"] = bag_loading(20_000 if quick else 100_000)
    return report


def format_report(report: dict[str, Any]) -> str:
    """A human-readable table of ``run_bench``'s result."""
    lines = [
        f"{'env':<16}{'qubits':>7}{'layers':>7}{'params':>7}{'infer us':>10}{'f+g B16 us':>12}"
        f"{'update us':>11}{'PennyLane us':>14}{'ratio':>8}"
    ]
    for r in report["envs"]:
        pl = f"{r['pennylane_update_us']:.0f}" if "pennylane_update_us" in r else "-"
        ratio = f"{r['speedup_vs_pennylane']:.0f}x" if "speedup_vs_pennylane" in r else "-"
        lines.append(
            f"{r['env_id']:<16}{r['n_qubits']:>7}{r['n_layers']:>7}{r['parameters']:>7}"
            f"{r['inference_us']:>10.1f}{r['forward_grad_b16_us']:>12.1f}{r['update_us']:>11.1f}{pl:>14}{ratio:>8}"
        )
    for r in report["envs"]:
        lines.append(f"{r['env_id']}: served policy (mean of A and B, one observation) {r['served_policy_inference_us']:.1f} us")
    for r in report["envs"]:
        if "pennylane_max_abs_q_diff" in r:
            lines.append(f"{r['env_id']}: max |Q_ours - Q_PennyLane| = {r['pennylane_max_abs_q_diff']:.2e}")
    if not report["pennylane"]:
        lines.append("PennyLane not timed: no side-by-side ratio (it needs: pip install -r requirements-bench.txt)")
    if "memory" in report:
        m = report["memory"]
        lines.append(f"memory: {m['growth_bytes']} bytes traced growth over {m['calls']} inferences")
    if "loading" in report:
        ld = report["loading"]
        rates = ", ".join(f"{k.replace('_rows_per_s', '').replace('_', ' ')}: {v:,.0f}/s"
                          for k, v in ld.items() if k.endswith("_per_s"))
        lines.append(f"bag loading ({ld['rows']} transitions): {rates}")
    return "\n".join(lines)
