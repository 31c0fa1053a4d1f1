"""The single-qubit circuit (quaternion scan) against the gate-by-gate reference it replaced.

Forward alone and forward + backward at B = 32 and 256 for the circuits ``SingleQubitQ``
builds at 5 layers (G = 3 * 5 * obs_dim + 2: MountainCar 32, CartPole 62, Acrobot 92), on
angles shaped as ``SingleQubitQ`` makes them, timed in interleaved blocks (reference, new,
reference, new, ...) in one process; medians of the blocks, their ratio, and the spread
(interquartile range / median). The reference is the
per-gate simulation kept in ``test/test_single_qubit.py``.

    CQ2L_THREADS=1 .venv/bin/python benchmarks/single_qubit_speed.py [--blocks 15] [--json]
"""

from __future__ import annotations

from cq2l_ros.threads import limit_threads

limit_threads()

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402

import numpy as np  # noqa: E402
from core_speed import interleaved  # noqa: E402

from cq2l_ros.quantum.single_qubit import SingleQubitCircuit  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "single_qubit_reference", pathlib.Path(__file__).resolve().parents[1] / "test" / "test_single_qubit.py")
reference = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reference)


def case(n_gates: int, batch: int, blocks: int) -> dict:
    """Reference and new timings of one circuit size, forward and forward + backward."""
    axes = (["Y", "Z", "X"] * n_gates)[: n_gates - 2] + ["Y", "Z"]
    rng = np.random.default_rng(0)
    # As SingleQubitQ makes them: the trained angles shared by the batch, the encodings (X) not.
    angles = np.repeat(rng.uniform(0.0, np.pi, size=(1, n_gates)), batch, axis=0)
    angles[:, 2:-2:3] = rng.uniform(-3.0, 3.0, size=(batch, (n_gates - 2) // 3))
    d_exp = rng.normal(size=(batch, 2))
    circuit = SingleQubitCircuit(axes, 2)
    calls = max(3, 3000 // batch)
    timed = interleaved({
        "reference_forward": lambda: reference.reference_forward(axes, 2, angles),
        "new_forward": lambda: circuit.forward(angles),
        "reference_forward_backward": lambda: reference.reference_backward(axes, 2, angles, d_exp),
        "new_forward_backward": lambda: circuit.backward(circuit.forward(angles, keep=True)[1], d_exp),
    }, calls, blocks)
    for what in ("forward", "forward_backward"):
        timed[f"ratio_{what}"] = timed[f"reference_{what}"]["median_us"] / timed[f"new_{what}"]["median_us"]
    return timed


def main() -> None:
    """Time every size; print a table or the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=15)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = {f"G{g}_B{b}": case(g, b, args.blocks) for g in (32, 62, 92) for b in (32, 256)}
    if args.json:
        print(json.dumps(results, indent=1))
        return
    for name, r in results.items():
        print(f"{name:9s} forward {r['reference_forward']['median_us']:8.0f} -> {r['new_forward']['median_us']:6.0f} us"
              f" ({r['ratio_forward']:5.1f}x)   forward+backward {r['reference_forward_backward']['median_us']:8.0f}"
              f" -> {r['new_forward_backward']['median_us']:6.0f} us ({r['ratio_forward_backward']:5.1f}x)"
              f"   spread {max(v['iqr_over_median'] for v in r.values() if isinstance(v, dict)):.0%}")


if __name__ == "__main__":
    main()
