"""A single-qubit data re-uploading circuit with adjoint gradients.

Every gate is a rotation ``exp(-i t P / 2)`` about one Pauli axis ``P`` with a per-sample
angle ``t`` (shared angles are simply broadcast), so a circuit is a list of axes and an
angle matrix of shape ``(B, G)``. Readouts are ``<Z>``, ``<X>``, ``<Y>``.
"""

from __future__ import annotations

import numpy as np

AXES = ("X", "Y", "Z")
READOUTS = ("Z", "X", "Y")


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


class SingleQubitCircuit:
    """One qubit, gates ``axes[g]`` with angles ``angles[:, g]``, read out on ``n_readouts`` axes."""

    def __init__(self, axes: list[str], n_readouts: int) -> None:
        if any(axis not in AXES for axis in axes):
            raise ValueError(f"gate axes must be among {AXES}, got {axes!r}")
        if not 1 <= n_readouts <= len(READOUTS):
            raise ValueError(f"a single qubit has at most 3 readouts (Z, X, Y), got {n_readouts}")
        self.axes = list(axes)
        self.n_readouts = n_readouts

    def _expectations(self, state: np.ndarray) -> np.ndarray:
        a, b = state[:, 0], state[:, 1]
        cross = a.conj() * b
        values = [np.abs(a) ** 2 - np.abs(b) ** 2, 2 * cross.real, 2 * cross.imag]
        return np.stack(values[: self.n_readouts], axis=1)

    def forward(self, angles: np.ndarray, keep: bool = False):
        """Expectations ``(B, n_readouts)``; with ``keep`` also the cache for ``backward``."""
        state = np.zeros((angles.shape[0], 2), dtype=complex)
        state[:, 0] = 1.0
        states = []
        for g, axis in enumerate(self.axes):
            state = _rotate(state, axis, angles[:, g])
            if keep:
                states.append(state)
        out = self._expectations(state)
        return out, ((angles, states) if keep else None)

    def backward(self, cache, d_expectations: np.ndarray) -> np.ndarray:
        """Gradient of ``sum(d_expectations * expectations)`` w.r.t. the angles, ``(B, G)``."""
        angles, states = cache
        weights = np.zeros((angles.shape[0], 3))
        weights[:, : self.n_readouts] = d_expectations
        w_z, w_x, w_y = weights.T
        a, b = states[-1][:, 0], states[-1][:, 1]
        # lambda = O psi with O = w_z Z + w_x X + w_y Y.
        lam = np.stack([w_z * a + (w_x - 1j * w_y) * b, (w_x + 1j * w_y) * a - w_z * b], axis=1)
        grads = np.empty_like(angles)
        for g in range(len(self.axes) - 1, -1, -1):
            axis = self.axes[g]
            grads[:, g] = np.imag(np.sum(lam.conj() * _apply_pauli(states[g], axis), axis=1))
            lam = _rotate(lam, axis, -angles[:, g])
        return grads
