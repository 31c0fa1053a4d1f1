"""The re-uploading ansatz of CQ2L as a batched statevector simulation with adjoint gradients.

Circuit (qubit q encodes input feature q), for layers ``l = 0 .. L-1``::

    RX(phi[l,q,0]) RY(phi[l,q,1]) RZ(phi[l,q,2]) on every qubit   # variational
    CZ on the ring                                                  # entangling
    RX(theta[b,l,q]) on every qubit                                 # encoding, per sample

then a final variational layer ``phi[L]`` and the expectations of Pauli-Z products.

Why it is fast: a product of RX gates is diagonal in the Hadamard basis,
``RX(t0) x ... x RX(tn) = H^n diag(exp(-i/2 sum_q t_q z_q)) H^n``. The H^n factors fold into
the batch-independent variational unitaries, so one layer costs one ``(B, N) @ (N, N)``
product and one element-wise phase; the phases of all layers come from a single real
matrix product. Gradients use the adjoint method: one backward sweep for every parameter
and input at once; the variational gradient is read off ``sum_b lambda_b psi_b^T`` by
contracting it with the Kronecker structure of the layer unitary.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType

import numpy as np

from cq2l_ros.quantum.backend import kernels, selected_backend
from cq2l_ros.quantum.statevector import (
    HADAMARD,
    check_qubits,
    cz_ring_diagonal,
    hadamard_all,
    kron_rows,
    kron_stack,
    pauli_z_product_signs,
    z_signs,
)

#: Gate order of one layer, as recorded in checkpoints.
LAYER_GATES = ("RX", "RY", "RZ", "CZ_RING", "ENC_RX")
FINAL_GATES = ("RX", "RY", "RZ")


def _ry_rx(ca: np.ndarray, sa: np.ndarray, cb: np.ndarray, sb: np.ndarray) -> np.ndarray:
    """``RY(b) RX(a)`` from the half-angle cosines and sines, shape ``(..., 2, 2)``."""
    out = np.empty(ca.shape + (2, 2), dtype=complex)
    out[..., 0, 0] = cb * ca + 1j * sb * sa
    out[..., 0, 1] = -sb * ca - 1j * cb * sa
    out[..., 1, 0] = sb * ca - 1j * cb * sa
    out[..., 1, 1] = cb * ca - 1j * sb * sa
    return out


def _half_angles(angles: np.ndarray):
    half = angles / 2
    cos, sin = np.cos(half), np.sin(half)
    phase = np.exp(-1j * half[..., 2])  # RZ(c) = diag(phase, conj(phase))
    return cos[..., 0], sin[..., 0], cos[..., 1], sin[..., 1], phase


def rotation_unitaries(angles: np.ndarray) -> np.ndarray:
    """``RZ(c) RY(b) RX(a)`` (RX applied first) for angles ``(..., 3)`` = (a, b, c)."""
    ca, sa, cb, sb, phase = _half_angles(angles)
    out = _ry_rx(ca, sa, cb, sb)
    out[..., 0, :] *= phase[..., None]
    out[..., 1, :] *= phase.conj()[..., None]
    return out


def rotation_angle_gradients(angles: np.ndarray, environment: np.ndarray) -> np.ndarray:
    """d/d(a, b, c) of ``2 Re sum_kl U_kl E_kl`` for ``U = RZ(c) RY(b) RX(a)``.

    ``angles`` has shape ``(..., 3)``, ``environment`` ``(..., 2, 2)``; returns ``(..., 3)``.
    Uses dU/da = U (-i X / 2), dU/db = RZ dRY RX and dU/dc = (-i Z / 2) U.
    """
    ca, sa, cb, sb, phase = _half_angles(angles)
    row_phase = np.stack([phase, phase.conj()], axis=-1)[..., :, None]  # (..., 2, 1)
    unitary = _ry_rx(ca, sa, cb, sb) * row_phase
    d_b = _ry_rx(ca, sa, -sb / 2, cb / 2) * row_phase
    weighted = unitary * environment
    # U X swaps the columns of U; Z flips the sign of its second row.
    g_a = np.real(-1j * np.sum(unitary[..., ::-1] * environment, axis=(-2, -1)))
    g_b = 2.0 * np.real(np.sum(d_b * environment, axis=(-2, -1)))
    g_c = np.real(-1j * (weighted[..., 0, :].sum(-1) - weighted[..., 1, :].sum(-1)))
    return np.stack([g_a, g_b, g_c], axis=-1)


@dataclass
class CircuitCache:
    """What the forward pass keeps for the backward pass."""

    factors: np.ndarray  # (L+1, n, 2, 2) single-qubit factors of each layer's Kronecker product
    krons: np.ndarray  # (L+1, N, N) those Kronecker products W_l
    phases: np.ndarray  # (B, L, N) encoding phases in the Hadamard basis
    chis: list  # states right after each encoding phase, each (B, N)
    final_state: np.ndarray  # (B, N)
    var_angles: np.ndarray  # (L+1, n, 3)


@dataclass
class CompiledCache:
    """What the compiled forward pass keeps for the compiled backward pass (see kernels.py)."""

    var_angles: np.ndarray  # (L+1, n, 3) of network 0, the one differentiated
    gates: tuple  # per-row 2x2 gates (L+1, n, 2, 2, R) real and imaginary, cos and sin of half angles
    states: tuple  # final states (N, R) and those before each gate, real and imaginary


class ReuploadingCircuit:
    """Simulator of the CQ2L ansatz for a fixed size: qubits, layers and observables.

    Angles are given explicitly: ``var_angles`` of shape ``(L+1, n, 3)`` shared by the
    batch, and ``enc_angles`` of shape ``(B, L, n)`` per sample. The Q-function maps
    observations and trainable parameters onto these.

    In the Hadamard basis the circuit reads: ``phi_0 = H^n CZ V_0 |0>``; per layer
    ``chi_l = D_l phi_l`` (diagonal encoding phases) and ``phi_{l+1} = G W_{l+1} chi_l`` with
    the constant ``G = H^n CZ H^n`` and ``W_l = kron_q(H U_lq H)``; the last layer is
    ``psi = W_L chi_{L-1}`` with ``W_L = kron_q(U_Lq H)``. Each ``W_l`` is a Kronecker
    product of 2x2 factors, built by broadcasting, so no N x N x N product is ever formed.

    ``backend`` (default: ``backend.selected_backend()``) picks the numpy path described here
    or the compiled kernels of ``kernels.py`` for ``forward``/``backward`` (and so for
    ``parameter_shift``); both give the same values to rounding. ``sampled_expectations`` and
    ``serving_operators`` always use numpy.
    """

    def __init__(
        self,
        n_qubits: int,
        n_layers: int,
        observables: list[list[int]],
        entangle: bool = True,
        backend: str | None = None,
    ) -> None:
        check_qubits(n_qubits)
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        if not observables:
            raise ValueError("at least one observable is needed")
        self.n_qubits = n_qubits
        self.n_layers = n_layers
        self.observables = [list(map(int, wires)) for wires in observables]
        self.entangle = entangle
        self.dim = 2**n_qubits
        self._z = z_signs(n_qubits)
        self._obs = pauli_z_product_signs(n_qubits, self.observables)
        self._hn = hadamard_all(n_qubits)
        self._cz = cz_ring_diagonal(n_qubits) if entangle else np.ones(self.dim)
        self._g = (self._hn * self._cz[None, :]) @ self._hn  # H^n CZ H^n, real symmetric
        self._g = self._g.astype(complex)  # complex @ real would cast G on every call
        self._g_t = np.ascontiguousarray(self._g.T)
        self._memo_angles: np.ndarray | None = None
        self._memo: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.backend = selected_backend(backend)
        self.kernels = kernels() if self.backend == "numba" else None

    def _compiled(self) -> ModuleType:
        """The compiled kernels, for the methods only the numba backend runs."""
        if self.kernels is None:
            raise RuntimeError(f"the {self.backend} backend has no compiled kernels")
        return self.kernels

    @property
    def n_observables(self) -> int:
        """Number of measured observables (one per action)."""
        return len(self.observables)

    def _layers(self, var_angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Factors, Kronecker products and the first state; memoised on the angles."""
        if self._memo is not None and self._memo_angles is not None and np.array_equal(var_angles, self._memo_angles):
            return self._memo
        factors = rotation_unitaries(var_angles)  # (L+1, n, 2, 2)
        factors[1:-1] = HADAMARD @ factors[1:-1] @ HADAMARD
        factors[-1] = factors[-1] @ HADAMARD
        krons = kron_stack(factors)
        first = self._hn @ (self._cz * krons[0][:, 0])
        self._memo_angles = var_angles.copy()
        self._memo = (factors, krons, first)
        return self._memo

    def serving_operators(self, var_angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(first state (N,), ops (L, N, N))`` with each layer's G and W folded into one
        matrix, transposed for row states: for fixed parameters, one product per layer.
        """
        _, krons, first = self._layers(var_angles)
        ops = krons[1:].copy()
        ops[:-1] = self._g[None] @ ops[:-1]
        return first, np.swapaxes(ops, 1, 2)

    @property
    def cz_diagonal(self) -> np.ndarray:
        """Diagonal of the entangling layer (+1/-1; all +1 without it), ``(N,)``."""
        return self._cz

    @property
    def z_signs(self) -> np.ndarray:
        """Pauli-Z eigenvalue per qubit and basis state, ``(n, N)``."""
        return self._z

    @property
    def observable_signs(self) -> np.ndarray:
        """Diagonals of the observables, ``(N, A)``."""
        return self._obs

    def _check_angles(self, var_angles: np.ndarray, enc_angles: np.ndarray) -> None:
        want = (self.n_layers + 1, self.n_qubits, 3)
        if var_angles.shape != want:
            raise ValueError(f"var_angles must have shape {want}, got {var_angles.shape}")
        if enc_angles.ndim != 3 or enc_angles.shape[1:] != (self.n_layers, self.n_qubits):
            raise ValueError(
                f"enc_angles must have shape (B, {self.n_layers}, {self.n_qubits}), "
                f"got {enc_angles.shape}"
            )

    def _evolve(self, var_angles: np.ndarray, enc_angles: np.ndarray, keep: bool):
        """Final states ``(B, N)`` and, with ``keep``, what the backward pass needs."""
        self._check_angles(var_angles, enc_angles)
        batch = enc_angles.shape[0]
        factors, krons, state = self._layers(var_angles)
        flat = enc_angles.reshape(batch * self.n_layers, self.n_qubits)
        if flat.shape[0] * self.dim < 4096:  # small: one complex exp per entry is cheapest
            phases = np.exp(-0.5j * (flat @ self._z))
        else:
            # exp(-i/2 sum_q t_q z_q) factorises over qubits: a Kronecker product of the
            # per-qubit phases (e^{-it/2}, e^{+it/2}), far cheaper than an exp per entry.
            half = np.exp(-0.5j * flat)
            phases = np.stack([half[:, 0], half[:, 0].conj()], axis=1)
            for q in range(1, self.n_qubits):
                phases = kron_rows(phases, np.stack([half[:, q], half[:, q].conj()], axis=1))
        phases = phases.reshape(batch, self.n_layers, self.dim)
        chis = []
        last = self.n_layers - 1
        for layer in range(self.n_layers):
            chi = phases[:, layer] * state
            state = chi @ krons[layer + 1].T
            if layer < last:
                state = state @ self._g_t
            if keep:
                chis.append(chi)
        if not keep:
            return state, None
        return state, CircuitCache(factors, krons, phases, chis, state, var_angles)

    def forward(
        self, var_angles: np.ndarray, enc_angles: np.ndarray, keep: bool = False
    ) -> tuple[np.ndarray, CircuitCache | CompiledCache | None]:
        """Expectations ``(B, n_observables)``; with ``keep`` also the cache for ``backward``."""
        if self.kernels is not None:
            self._check_angles(var_angles, enc_angles)
            var = np.ascontiguousarray(var_angles, dtype=float)
            return self.forward_rows(var[None], np.zeros(enc_angles.shape[0], dtype=np.int64), enc_angles, keep)
        state, cache = self._evolve(var_angles, enc_angles, keep)
        return self.probabilities_of(state) @ self._obs, cache

    def forward_rows(
        self, var_stack: np.ndarray, net: np.ndarray, enc_angles: np.ndarray, keep: bool = False
    ) -> tuple[np.ndarray, CompiledCache | None]:
        """Compiled backend only: expectations ``(R, n_observables)`` of rows of several
        networks in one pass, row ``r`` with ``var_stack[net[r]]`` ``(K, L+1, n, 3)``; with
        ``keep`` a cache whose ``backward`` differentiates network 0 over the leading rows.
        """
        k = self._compiled()
        enc = np.ascontiguousarray(enc_angles, dtype=float)
        expectations, gates, states = k.forward(var_stack, net, enc, self._cz, self._obs, enc.shape[0] if keep else 0)
        if not keep:
            return expectations, None
        return expectations, CompiledCache(var_stack[0], gates, states)

    @staticmethod
    def probabilities_of(state: np.ndarray) -> np.ndarray:
        """Computational-basis probabilities of states ``(B, N)``."""
        return state.real**2 + state.imag**2

    def sampled_expectations(
        self, var_angles: np.ndarray, enc_angles: np.ndarray, shots: int, rng: np.random.Generator
    ) -> np.ndarray:
        """Expectations estimated from ``shots`` computational-basis measurements per sample,
        as a QPU reports them (all observables are Z products, so one setting serves all).
        """
        state, _ = self._evolve(var_angles, enc_angles, keep=False)
        probs = self.probabilities_of(state)
        probs = probs / probs.sum(axis=1, keepdims=True)
        counts = np.stack([rng.multinomial(shots, p) for p in probs])
        return (counts @ self._obs) / shots

    def backward(
        self, cache: CircuitCache | CompiledCache, d_expectations: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gradients of ``sum(d_expectations * expectations)``.

        Returns ``(d_var_angles (L+1, n, 3), d_enc_angles (B, L, n))``. With a compiled
        cache of more rows than ``d_expectations`` has, the leading rows are differentiated.
        """
        if isinstance(cache, CompiledCache):
            d_exp = np.ascontiguousarray(d_expectations, dtype=float)
            return self._compiled().backward(cache.var_angles, cache.gates, cache.states, self._cz, self._obs, d_exp)
        n_layers, dim = self.n_layers, self.dim
        weights = d_expectations @ self._obs.T  # diagonal of the effective observable
        lam = weights * cache.final_state
        couplings = np.zeros((n_layers + 1, dim, dim), dtype=complex)
        krons_conj = cache.krons.conj()
        d_enc = np.empty((lam.shape[0], n_layers, self.n_qubits))
        for layer in range(n_layers, 0, -1):
            if layer < n_layers:
                lam = lam @ self._g  # G is real symmetric: G^dagger = G
            chi = cache.chis[layer - 1]
            couplings[layer] = lam.conj().T @ chi
            lam = lam @ krons_conj[layer]
            d_enc[:, layer - 1] = np.imag(lam.conj() * chi) @ self._z.T
            lam = cache.phases[:, layer - 1].conj() * lam
        couplings[0][:, 0] = self._cz * (self._hn @ lam.sum(axis=0).conj())
        envs = self._environments(couplings, cache.factors)
        # Environments of the factors -> environments of the bare rotations U.
        envs[1:-1] = HADAMARD @ envs[1:-1] @ HADAMARD
        envs[-1] = envs[-1] @ HADAMARD
        d_var = rotation_angle_gradients(cache.var_angles, envs)
        return d_var, d_enc

    def _environments(self, couplings: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """``E[c, q] = d/dU_q sum_kl (U_0 x ... x U_{n-1})_kl C_kl`` for every layer c."""
        count, n = couplings.shape[0], self.n_qubits
        # Interleave row and column bits so that qubit q owns one axis of size 4.
        order = [0] + [1 + q for pair in zip(range(n), range(n, 2 * n)) for q in pair]
        tensor = couplings.reshape((count,) + (2,) * (2 * n)).transpose(order).reshape(count, 4**n)
        vectors = rotations.reshape(count, n, 4)
        # suffixes[q] = kron(u_q, ..., u_{n-1}); the left part is contracted as we go.
        suffixes = [np.ones((count, 1), dtype=complex)] * (n + 1)
        for q in range(n - 1, 0, -1):
            suffixes[q] = kron_rows(vectors[:, q], suffixes[q + 1])
        envs = np.empty((count, n, 4), dtype=complex)
        left = tensor
        for q in range(n):
            block = left.reshape(count, 4, -1)
            envs[:, q] = np.matmul(block, suffixes[q + 1][:, :, None])[..., 0]
            if q < n - 1:
                left = np.matmul(vectors[:, q, None, :], block)[:, 0]
        return envs.reshape(count, n, 2, 2)

    def parameter_shift(
        self, var_angles: np.ndarray, enc_angles: np.ndarray, d_expectations: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The same gradients as ``backward`` by the parameter-shift rule.

        Every gate here is ``exp(-i t P / 2)`` with a Pauli ``P``, so
        ``d<O>/dt = (<O>(t + pi/2) - <O>(t - pi/2)) / 2``: what a QPU can evaluate.
        """
        shift = np.pi / 2
        d_var = np.zeros_like(var_angles)
        for index in np.ndindex(var_angles.shape):
            plus, minus = var_angles.copy(), var_angles.copy()
            plus[index] += shift
            minus[index] -= shift
            diff = self.forward(plus, enc_angles)[0] - self.forward(minus, enc_angles)[0]
            d_var[index] = np.sum(d_expectations * diff) / 2
        d_enc = np.zeros_like(enc_angles)
        for layer in range(self.n_layers):
            for q in range(self.n_qubits):
                plus, minus = enc_angles.copy(), enc_angles.copy()
                plus[:, layer, q] += shift
                minus[:, layer, q] -= shift
                diff = self.forward(var_angles, plus)[0] - self.forward(var_angles, minus)[0]
                d_enc[:, layer, q] = np.sum(d_expectations * diff, axis=1) / 2
        return d_var, d_enc
