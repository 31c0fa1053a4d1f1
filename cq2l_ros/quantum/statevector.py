"""Small building blocks of the batched statevector simulator.

Conventions used throughout the package: qubit 0 is the most significant bit of a basis
index (the ordering of ``np.kron(U0, U1, ...)`` and of PennyLane's wires), states are
stored as rows of shape ``(batch, 2**n)`` and gates act on them as ``state @ gate.T``.
"""

from __future__ import annotations

import numpy as np

MAX_QUBITS = 8

_I2 = np.eye(2, dtype=complex)
PAULI_X = np.array([[0, 1], [1, 0]], dtype=complex)
PAULI_Y = np.array([[0, -1j], [1j, 0]], dtype=complex)
PAULI_Z = np.array([[1, 0], [0, -1]], dtype=complex)
HADAMARD = np.array([[1, 1], [1, -1]], dtype=float) / np.sqrt(2.0)


def check_qubits(n_qubits: int) -> None:
    """Raise ``ValueError`` unless ``1 <= n_qubits <= MAX_QUBITS``."""
    if not isinstance(n_qubits, (int, np.integer)) or not 1 <= n_qubits <= MAX_QUBITS:
        raise ValueError(f"n_qubits must be an integer in 1..{MAX_QUBITS}, got {n_qubits!r}")


def z_signs(n_qubits: int) -> np.ndarray:
    """Eigenvalue (+1/-1) of Pauli-Z on each qubit for each basis state, shape ``(n, 2**n)``."""
    index = np.arange(2**n_qubits)
    shifts = (n_qubits - 1 - np.arange(n_qubits))[:, None]
    return 1.0 - 2.0 * ((index[None, :] >> shifts) & 1)


def pauli_z_product_signs(n_qubits: int, observables: list[list[int]]) -> np.ndarray:
    """Diagonals of Pauli-Z products, shape ``(2**n, len(observables))``.

    ``observables[a]`` lists the qubits whose Z operators are multiplied, e.g. ``[0, 1]``
    is Z0 Z1. An empty list is the identity.
    """
    signs = z_signs(n_qubits)
    columns = []
    for wires in observables:
        if len(set(wires)) != len(wires) or any(not 0 <= q < n_qubits for q in wires):
            raise ValueError(f"observable {wires!r} names qubits outside 0..{n_qubits - 1}")
        column = np.ones(2**n_qubits)
        for q in wires:
            column = column * signs[q]
        columns.append(column)
    return np.stack(columns, axis=1)


def ring_pairs(n_qubits: int) -> list[tuple[int, int]]:
    """Qubit pairs of the CZ ring: none for one qubit, one pair for two, a closed ring above."""
    if n_qubits == 1:
        return []
    if n_qubits == 2:
        return [(0, 1)]
    return [(q, (q + 1) % n_qubits) for q in range(n_qubits)]


def cz_ring_diagonal(n_qubits: int) -> np.ndarray:
    """Diagonal (+1/-1) of the product of CZ gates on the ring, shape ``(2**n,)``."""
    bits = (1.0 - z_signs(n_qubits)) / 2.0
    diagonal = np.ones(2**n_qubits)
    for a, b in ring_pairs(n_qubits):
        diagonal = diagonal * (1.0 - 2.0 * bits[a] * bits[b])
    return diagonal


def hadamard_all(n_qubits: int) -> np.ndarray:
    """H on every qubit as a real ``(2**n, 2**n)`` matrix (symmetric and its own inverse)."""
    matrix = np.ones((1, 1))
    for _ in range(n_qubits):
        matrix = np.kron(matrix, HADAMARD)
    return matrix


def rx(theta: np.ndarray) -> np.ndarray:
    """RX(theta) = exp(-i theta X / 2) for an array of angles, shape ``(..., 2, 2)``."""
    c, s = np.cos(np.asarray(theta) / 2), np.sin(np.asarray(theta) / 2)
    return np.stack([np.stack([c + 0j, -1j * s], -1), np.stack([-1j * s, c + 0j], -1)], -2)


def ry(theta: np.ndarray) -> np.ndarray:
    """RY(theta) = exp(-i theta Y / 2) for an array of angles, shape ``(..., 2, 2)``."""
    c, s = np.cos(np.asarray(theta) / 2), np.sin(np.asarray(theta) / 2)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2).astype(complex)


def rz(theta: np.ndarray) -> np.ndarray:
    """RZ(theta) = exp(-i theta Z / 2) for an array of angles, shape ``(..., 2, 2)``."""
    half = np.asarray(theta) / 2
    zero = np.zeros_like(half) + 0j
    return np.stack(
        [np.stack([np.exp(-1j * half), zero], -1), np.stack([zero, np.exp(1j * half)], -1)], -2
    )


def kron_rows(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Row-wise Kronecker product of two stacks of vectors ``(c, a)`` and ``(c, b)``."""
    return (left[:, :, None] * right[:, None, :]).reshape(left.shape[0], -1)


def kron_stack(matrices: np.ndarray) -> np.ndarray:
    """``kron(M[:, 0], M[:, 1], ...)`` for a stack ``(c, n, 2, 2)``; returns ``(c, 2**n, 2**n)``."""
    count, n_qubits = matrices.shape[:2]
    result = matrices[:, 0]
    for q in range(1, n_qubits):
        dim = result.shape[1] * 2
        result = (result[:, :, None, :, None] * matrices[:, q, None, :, None, :]).reshape(count, dim, dim)
    return result
