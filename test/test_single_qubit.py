"""The single-qubit circuit against the gate-by-gate statevector simulation it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from cq2l_ros.quantum.single_qubit import AXES, SingleQubitCircuit


def _rotate(state: np.ndarray, axis: str, theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta / 2), np.sin(theta / 2)
    a, b = state[:, 0], state[:, 1]
    if axis == "X":
        return np.stack([c * a - 1j * s * b, c * b - 1j * s * a], axis=1)
    if axis == "Y":
        return np.stack([c * a - s * b, s * a + c * b], axis=1)
    return np.stack([np.exp(-0.5j * theta) * a, np.exp(0.5j * theta) * b], axis=1)


def _apply_pauli(state: np.ndarray, axis: str) -> np.ndarray:
    a, b = state[:, 0], state[:, 1]
    if axis == "X":
        return np.stack([b, a], axis=1)
    if axis == "Y":
        return np.stack([-1j * b, 1j * a], axis=1)
    return np.stack([a, -b], axis=1)


def reference_forward(axes: list[str], n_readouts: int, angles: np.ndarray) -> tuple[np.ndarray, list]:
    """Gate by gate on the 2-vector state: the expectations and every state after a gate."""
    state = np.zeros((angles.shape[0], 2), dtype=complex)
    state[:, 0] = 1.0
    states = []
    for g, axis in enumerate(axes):
        state = _rotate(state, axis, angles[:, g])
        states.append(state)
    a, b = state[:, 0], state[:, 1]
    cross = a.conj() * b
    values = [np.abs(a) ** 2 - np.abs(b) ** 2, 2 * cross.real, 2 * cross.imag]
    return np.stack(values[:n_readouts], axis=1), states


def reference_backward(axes: list[str], n_readouts: int, angles: np.ndarray, d_expectations: np.ndarray) -> np.ndarray:
    """Adjoint gradient gate by gate, un-rotating the back-propagated observable."""
    _, states = reference_forward(axes, n_readouts, angles)
    weights = np.zeros((angles.shape[0], 3))
    weights[:, :n_readouts] = d_expectations
    w_z, w_x, w_y = weights.T
    a, b = states[-1][:, 0], states[-1][:, 1]
    lam = np.stack([w_z * a + (w_x - 1j * w_y) * b, (w_x + 1j * w_y) * a - w_z * b], axis=1)
    grads = np.empty_like(angles)
    for g in range(len(axes) - 1, -1, -1):
        axis = axes[g]
        grads[:, g] = np.imag(np.sum(lam.conj() * _apply_pauli(states[g], axis), axis=1))
        lam = _rotate(lam, axis, -angles[:, g])
    return grads


def random_case(seed: int, batch: int, n_gates: int, n_readouts: int):
    rng = np.random.default_rng(seed)
    axes = [AXES[k] for k in rng.integers(0, 3, size=n_gates)]
    angles = rng.uniform(-4.0, 4.0, size=(batch, n_gates))
    d_expectations = rng.normal(size=(batch, n_readouts))
    return axes, angles, d_expectations


@pytest.mark.parametrize("n_gates", [1, 2, 3, 5, 8, 17, 32, 62, 92, 33])
@pytest.mark.parametrize("batch", [1, 7, 32])
@pytest.mark.parametrize("n_readouts", [1, 2, 3])
def test_matches_gate_by_gate_reference(n_gates, batch, n_readouts):
    axes, angles, d_exp = random_case(1000 * n_gates + 10 * batch + n_readouts, batch, n_gates, n_readouts)
    circuit = SingleQubitCircuit(axes, n_readouts)
    want, _ = reference_forward(axes, n_readouts, angles)
    plain, none = circuit.forward(angles)
    kept, cache = circuit.forward(angles, keep=True)
    assert none is None and plain.shape == (batch, n_readouts)
    np.testing.assert_allclose(plain, want, rtol=0, atol=1e-10)
    np.testing.assert_allclose(kept, want, rtol=0, atol=1e-10)
    grads = circuit.backward(cache, d_exp)
    assert grads.shape == (batch, n_gates)
    np.testing.assert_allclose(grads, reference_backward(axes, n_readouts, angles, d_exp), rtol=0, atol=1e-10)


def test_the_cartpole_circuit_matches_the_reference():
    axes = ["Y", "Z", "X"] * 20 + ["Y", "Z"]  # SingleQubitQ on CartPole: 5 layers x 4 inputs
    rng = np.random.default_rng(3)
    angles = rng.uniform(-10.0, 10.0, size=(256, len(axes)))
    d_exp = rng.normal(size=(256, 2))
    circuit = SingleQubitCircuit(axes, 2)
    got, cache = circuit.forward(angles, keep=True)
    np.testing.assert_allclose(got, reference_forward(axes, 2, angles)[0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(circuit.backward(cache, d_exp), reference_backward(axes, 2, angles, d_exp),
                               rtol=0, atol=1e-10)


def test_gradient_matches_finite_differences():
    axes, angles, d_exp = random_case(5, 3, 7, 3)
    circuit = SingleQubitCircuit(axes, 3)
    grads = circuit.backward(circuit.forward(angles, keep=True)[1], d_exp)
    eps = 1e-6
    numeric = np.zeros_like(angles)
    for idx in np.ndindex(angles.shape):
        plus, minus = angles.copy(), angles.copy()
        plus[idx] += eps
        minus[idx] -= eps
        numeric[idx] = np.sum(d_exp * (circuit.forward(plus)[0] - circuit.forward(minus)[0])) / (2 * eps)
    np.testing.assert_allclose(grads, numeric, rtol=0, atol=1e-8)


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_a_non_finite_angle_spoils_its_own_sample_only(bad):
    axes, angles, d_exp = random_case(9, 4, 11, 2)
    angles[1, 4] = bad  # e.g. lam * s overflowed for sample 1
    circuit = SingleQubitCircuit(axes, 2)
    with np.errstate(invalid="ignore"):
        want, _ = reference_forward(axes, 2, angles)
        want_grads = reference_backward(axes, 2, angles, d_exp)
        plain, _ = circuit.forward(angles)
        kept, cache = circuit.forward(angles, keep=True)
        grads = circuit.backward(cache, d_exp)
    for got in (plain, kept):
        assert np.all(np.isnan(got[1])) and np.all(np.isnan(want[1]))
        np.testing.assert_allclose(np.delete(got, 1, axis=0), np.delete(want, 1, axis=0), rtol=0, atol=1e-10)
    assert np.all(np.isnan(grads[1])) and np.all(np.isnan(want_grads[1]))
    np.testing.assert_allclose(np.delete(grads, 1, axis=0), np.delete(want_grads, 1, axis=0), rtol=0, atol=1e-10)


def test_accepts_float32_angles_and_computes_in_float64():
    axes, angles, d_exp = random_case(2, 5, 9, 3)
    angles = angles.astype(np.float32)
    circuit = SingleQubitCircuit(axes, 3)
    got, cache = circuit.forward(angles, keep=True)
    want = reference_forward(axes, 3, angles.astype(float))[0]
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
