"""How far the package's density-matrix noise model is from a device's.

Q-values of one checkpoint on observations its exact policy visits, under

- ``aer_*``: the routed circuit in Aer with the device's noise model (``NoiseModel.from_backend``
  of the qubits it uses), step by step: gate errors only, then T1/T2 relaxation over each
  gate's duration, then the per-qubit readout errors (exact expectations: no shots);
- ``package_*``: the logical circuit in ``quantum.density`` with the device's median rates
  (``device.calibration_rates``), and the same with the two-qubit rate scaled by the routed /
  logical two-qubit count (the SWAPs routing adds).

    python scripts/device_agreement.py --checkpoint docs/results/qpu/policy_CartPole-v0.json \
        --backend fake_sherbrooke --observations 100
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros import protocol
from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
from cq2l_ros.export import device


def visited_observations(policy: GreedyPolicy, env_id: str, count: int, seed: int = 0) -> np.ndarray:
    """The first ``count`` observations of the exact policy's validation episodes of run seed ``seed``."""
    from cq2l_ros.evaluation import make_env

    env = make_env(env_id)
    seen: list[np.ndarray] = []
    try:
        for episode_seed in protocol.episode_seeds(protocol.VALIDATION, seed, 100):
            obs, _ = env.reset(seed=episode_seed)
            done = False
            while not done and len(seen) < count:
                seen.append(np.asarray(obs, dtype=float))
                obs, _, terminated, truncated, _ = env.step(int(policy.act(np.asarray(obs, dtype=float))))
                done = terminated or truncated
            if len(seen) >= count:
                break
    finally:
        env.close()
    return np.array(seen)


def _aer_expectations(compact: Any, observables: list, values: np.ndarray, noise_model: Any | None) -> np.ndarray:
    aer = device.require("qiskit_aer", "the agreement study")
    primitives = device.require("qiskit_aer.primitives", "the agreement study")
    simulator = aer.AerSimulator(method="density_matrix", noise_model=noise_model)
    estimator = primitives.EstimatorV2.from_backend(simulator)
    return np.asarray(estimator.run([(compact, observables, values[:, None, :])]).result()[0].data.evs, dtype=float)


def measure(checkpoint_path: str, backend_name: str, count: int = 100, seed: int = 0) -> dict[str, Any]:
    """Q-values of every variant (see the module) and their distances to the full device model."""
    from qiskit_aer.noise import NoiseModel

    from cq2l_ros.quantum.density import NoiseModel as PackageNoise
    from cq2l_ros.quantum.density import noisy_q_values

    start = time.perf_counter()
    checkpoint = Checkpoint.load(checkpoint_path)
    policy = GreedyPolicy(checkpoint)
    env_id = checkpoint.metadata.get("env_id")
    obs = visited_observations(policy, env_id, count, seed)
    backend = device.resolve_backend(backend_name)
    qfunctions = checkpoint.qfunctions()
    variants: dict[str, list[np.ndarray]] = {}
    reports, rates_used = {}, {}
    for name in checkpoint.policy:
        qf = qfunctions[name]
        logical = device.logical_circuit(qf).remove_final_measurements(inplace=False)
        routed = device.transpile(logical, backend, seed)
        report = device.transpile_report(routed, backend, logical)
        reports[name] = report
        final = routed.layout.final_index_layout(filter_ancillas=True)
        compact, physical = device.compact(routed)
        position = {p: i for i, p in enumerate(physical)}
        observables = device.logical_observables([[position[final[q]] for q in o] for o in qf.circuit.observables],
                                                 len(physical))
        values = device.parameter_array(routed, qf, obs)
        restricted = device.restricted_backend(backend, physical)
        models = {
            "aer_ideal": None,
            "aer_gate_errors": NoiseModel.from_backend(restricted, thermal_relaxation=False, readout_error=False),
            "aer_gates_t1_t2": NoiseModel.from_backend(restricted, readout_error=False),
        }
        nu = qf.params["nu"]
        for label, model in models.items():
            variants.setdefault(label, []).append(_aer_expectations(compact, observables, values, model) * nu)
        # Readout: each bit flipped with its qubit's measure error (Aer's ReadoutError of a Target is
        # symmetric), so a Z product contracts by prod(1 - 2 e_q) over the qubits it reads.
        measure_error = {p: backend.target["measure"][(p,)].error for p in physical}
        contraction = np.array([np.prod([1 - 2 * measure_error[final[q]] for q in o]) for o in qf.circuit.observables])
        variants.setdefault("aer_device", []).append(variants["aer_gates_t1_t2"][-1] * contraction)
        rates = device.calibration_rates(backend, physical)
        rates_used[name] = rates
        scale = report["two_qubit_gates"] / report["logical_two_qubit_gates"]
        for label, noise in (("package_median_rates", PackageNoise(**rates)),
                             ("package_routed_two_qubit_rate",
                              PackageNoise(**{**rates, "depol2": min(1.0, rates["depol2"] * scale)}))):
            variants.setdefault(label, []).append(noisy_q_values(qf, obs, noise, 0, np.random.default_rng(0)))
        variants.setdefault("statevector", []).append(qf.q_values(obs))
    q = {label: np.mean(members, axis=0) for label, members in variants.items()}
    reference = q["aer_device"]
    shift = np.abs(reference - q["statevector"])
    rows = {}
    for label, values in q.items():
        diff = np.abs(values - reference)
        rows[label] = {
            "mean_abs_dq_to_aer_device": float(diff.mean()),
            "max_abs_dq_to_aer_device": float(diff.max()),
            "greedy_agreement_with_aer_device": float(np.mean(values.argmax(1) == reference.argmax(1))),
            "greedy_agreement_with_exact": float(np.mean(values.argmax(1) == q["statevector"].argmax(1))),
            "mean_abs_q": float(np.abs(values).mean()),
        }
    return {
        "checkpoint": checkpoint_path, "env_id": env_id, "backend": backend.name, "observations": int(len(obs)),
        "observation_source": f"the exact policy's validation episodes of run seed {seed}",
        "noise_shift_mean_abs_dq": float(shift.mean()), "noise_shift_max_abs_dq": float(shift.max()),
        "variants": rows, "transpile": reports, "package_rates": rates_used,
        "seconds": round(time.perf_counter() - start, 1),
    }


def main(argv: list[str] | None = None) -> int:
    """Measure and print (and with ``--out`` write) the agreement as JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="docs/results/qpu/policy_CartPole-v0.json")
    p.add_argument("--backend", default="fake_sherbrooke")
    p.add_argument("--observations", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON file to write")
    args = p.parse_args(argv)
    result = measure(args.checkpoint, args.backend, args.observations, args.seed)
    text = json.dumps(result, indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text, end="")
    return 0
