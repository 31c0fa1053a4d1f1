"""The CQ2L circuit under noise, as a QPU would run it: a density-matrix simulation in numpy.

Noise model (``NoiseModel``; the conventions of Qiskit Aer's ``depolarizing_error``,
``amplitude_damping_error`` and ``ReadoutError``, so the same numbers mean the same there):

- after every one-qubit gate (the variational RX, RY, RZ and the encoding RX), a
  depolarizing channel ``rho -> (1 - depol1) rho + depol1 Tr_q(rho) x I/2`` on its qubit,
  then amplitude damping with probability ``damping``;
- after every CZ of the ring, ``rho -> (1 - depol2) rho + depol2 Tr_ab(rho) x I/4`` on its two
  qubits, then amplitude damping on each of them;
- at the measurement, each bit is read flipped with probability ``readout``.

``depol1`` and ``depol2`` are depolarizing parameters (Aer's ``param``), not Pauli error
probabilities: a fraction ``depol`` of the state is replaced by the maximally mixed one.

The state is kept in a paired layout, ``(B, 4**n)``: one axis of size 4 per qubit holding its
(row bit, column bit) pair, qubit 0 first, as in the statevector code. A gate and the noise
after it are one small superoperator (4 x 4 for one qubit, 16 x 16 for a CZ) that meets its
qubits as the leading axes: one matrix product, then the leading axis rotates to the end
(``NoisyCircuit._sweep``). Nothing of size ``4**n x 4**n`` is ever formed: 8 qubits are
65,536 complex numbers per state. The three variational rotations of a qubit and their noise
fuse into one 4 x 4 matrix. Measured on a shared 2-core machine, one BLAS thread, 5 layers:
0.5-4 ms per circuit for CartPole-v0 (4 qubits), 4-15 ms for Acrobot-v1 (6), 0.2-0.4 s at 8.
"""

from __future__ import annotations

import json
import math
import os
import weakref
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.fileio import MAX_SETTINGS_BYTES, InputFileError, read_text_bounded, shorten
from cq2l_ros.quantum.statevector import check_qubits, pauli_z_product_signs, ring_pairs, rx, ry, rz


class NoiseError(ValueError):
    """A noise model that cannot be used; the message says why."""


@dataclass(frozen=True)
class NoiseModel:
    """Rates of the noise channels (all 0: no noise)."""

    #: Depolarizing parameter after each one-qubit gate, in [0, 1].
    depol1: float = 0.0
    #: Two-qubit depolarizing parameter after each CZ, in [0, 1].
    depol2: float = 0.0
    #: Amplitude-damping probability after each gate on each of its qubits, in [0, 1].
    damping: float = 0.0
    #: Probability that a measured bit is read flipped, in [0, 1].
    readout: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise NoiseError(f"noise {f.name} must be a number in [0, 1], got {shorten(repr(value), 60)}")
            object.__setattr__(self, f.name, float(value))

    @property
    def is_ideal(self) -> bool:
        """True if every rate is 0."""
        return not any(getattr(self, f.name) for f in fields(self))

    def as_dict(self) -> dict[str, float]:
        """The rates by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, values: Any, source: str = "noise") -> NoiseModel:
        """From ``{"depol1": ..., ...}``; unknown keys are an error."""
        if not isinstance(values, dict):
            raise NoiseError(f"{source}: a noise model is a mapping of rates, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known, key=repr)  # keys of a parsed file may be of any type
        if unknown:
            raise NoiseError(f"{source}: unknown noise rate {shorten(repr(unknown[0]), 60)}; "
                             f"known: {', '.join(sorted(known))}")
        return cls(**values)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's pairs as a dict; ``ValueError`` for a key given twice (the last would win)."""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        twice = ""
        for key, _ in pairs:  # the first key given a second time
            if key in seen:
                twice = key
                break
            seen.add(key)
        raise ValueError(f"the key {shorten(repr(twice), 60)} is given twice in one object")
    return obj


def parse_noise(spec: str) -> NoiseModel:
    """A noise model from ``depol1=0.001,depol2=0.01,damping=0.001,readout=0.02`` (rates not
    named are 0), or from a JSON or YAML file holding the same keys; ``''`` is no noise.
    """
    spec = spec.strip()
    if not spec:
        return NoiseModel()
    path = Path(spec)
    if "=" not in spec or os.path.isfile(spec):  # os.path: False (not OSError) for a name too long
        try:
            text = read_text_bounded(path, MAX_SETTINGS_BYTES, "a noise file")
        except InputFileError as err:
            reason = str(err).removeprefix(f"{path}: ")
            raise NoiseError(f"noise {shorten(repr(spec), 80)}: neither rate=value pairs nor a usable file "
                             f"({reason})") from None
        if path.suffix.lower() == ".json":
            try:
                values: Any = json.loads(text, object_pairs_hook=_unique_keys)
            except (ValueError, RecursionError) as err:
                reason = "nested too deeply" if isinstance(err, RecursionError) else shorten(str(err))
                raise NoiseError(f"{path}: not valid JSON: {reason}") from None
        else:
            from cq2l_ros.yamlio import load_yaml_bounded  # here: importing the package needs no yaml

            try:
                values = load_yaml_bounded(text, str(path))
            except InputFileError as err:
                raise NoiseError(str(err)) from None
        return NoiseModel.from_dict(values, str(path))
    rates: dict[str, Any] = {}
    for item in spec.split(","):
        key, sep, value = item.partition("=")
        try:
            rates[key.strip()] = float(value)
        except ValueError:
            raise NoiseError(f"noise: {shorten(repr(item), 60)} is not rate=number") from None
        if not sep:
            raise NoiseError(f"noise: {shorten(repr(item), 60)} is not rate=number")
    return NoiseModel.from_dict(rates, "noise")


# ---- superoperators: S[(i, j), (a, b)] maps rho[a, b] to rho'[i, j] ----------------------------


def unitary_superop(unitary: np.ndarray) -> np.ndarray:
    """``rho -> U rho U^dagger`` for unitaries ``(..., d, d)``; returns ``(..., d*d, d*d)``."""
    d = unitary.shape[-1]
    out = unitary[..., :, None, :, None] * unitary.conj()[..., None, :, None, :]
    return out.reshape(unitary.shape[:-2] + (d * d, d * d))


def kraus_superop(operators: list[np.ndarray]) -> np.ndarray:
    """``rho -> sum_k K rho K^dagger``."""
    return np.sum([unitary_superop(k) for k in operators], axis=0)


def depolarizing_superop(param: float, n_qubits: int) -> np.ndarray:
    """``rho -> (1 - param) rho + param Tr(rho) I / d`` on ``n_qubits`` qubits."""
    d = 2**n_qubits
    identity = np.eye(d).reshape(-1)
    return (1.0 - param) * np.eye(d * d) + param * np.outer(identity, identity) / d


def damping_superop(gamma: float) -> np.ndarray:
    """Amplitude damping with probability ``gamma``, one qubit."""
    k0 = np.array([[1.0, 0.0], [0.0, math.sqrt(1.0 - gamma)]])
    k1 = np.array([[0.0, math.sqrt(gamma)], [0.0, 0.0]])
    return kraus_superop([k0, k1])


def _pair_superop(single: np.ndarray) -> np.ndarray:
    """A one-qubit superoperator on each of two qubits, in the pair's (i1 i2, j1 j2) order."""
    tensor = np.einsum("ijab,klcd->ikjlacbd", single.reshape(2, 2, 2, 2), single.reshape(2, 2, 2, 2))
    return tensor.reshape(16, 16)


_CZ = np.diag([1.0, 1.0, 1.0, -1.0]).astype(complex)


def _paired(superop: np.ndarray) -> np.ndarray:
    """A two-qubit superoperator from (i1 i2, j1 j2) index order to the paired (i1 j1, i2 j2)."""
    return superop.reshape((2,) * 8).transpose(0, 2, 1, 3, 4, 6, 5, 7).reshape(16, 16)


def _unpair(state: np.ndarray, n_qubits: int) -> np.ndarray:
    """Density matrices ``(B, N, N)`` from the paired layout ``(B, 4**n)``."""
    batch, n = state.shape[0], n_qubits
    tensor = state.reshape((batch,) + (2,) * (2 * n))  # (r0, c0, r1, c1, ...)
    order = [0] + [1 + 2 * q for q in range(n)] + [2 + 2 * q for q in range(n)]
    return tensor.transpose(order).reshape(batch, 2**n, 2**n)


def _paired_diagonal(state: np.ndarray, n_qubits: int) -> np.ndarray:
    """The diagonal ``(B, N)`` of density matrices in the paired layout: entries (0, 0) and (1, 1) per qubit."""
    tensor = state.reshape((state.shape[0],) + (4,) * n_qubits)
    for q in range(n_qubits):
        tensor = tensor.take([0, 3], axis=1 + q)
    return tensor.reshape(state.shape[0], -1)


class NoisyCircuit:
    """The re-uploading circuit of ``ReuploadingCircuit`` (same angles, same gate order) under
    a ``NoiseModel``, simulated on density matrices.
    """

    def __init__(self, n_qubits: int, n_layers: int, observables: list[list[int]], noise: NoiseModel,
                 entangle: bool = True) -> None:
        check_qubits(n_qubits)
        self.n_qubits, self.n_layers, self.noise = n_qubits, n_layers, noise
        self.observables = [list(map(int, o)) for o in observables]
        self.dim = 2**n_qubits
        self._obs = pauli_z_product_signs(n_qubits, self.observables)
        self._pairs = ring_pairs(n_qubits) if entangle else []
        self._after1 = damping_superop(noise.damping) @ depolarizing_superop(noise.depol1, 1)
        after2 = _pair_superop(damping_superop(noise.damping)) @ depolarizing_superop(noise.depol2, 2)
        self._cz = _paired(after2 @ unitary_superop(_CZ))
        self._memo_angles: np.ndarray | None = None
        self._memo_var: np.ndarray | None = None

    @classmethod
    def of(cls, circuit: Any, noise: NoiseModel) -> NoisyCircuit:
        """The noisy version of a ``ReuploadingCircuit``."""
        return cls(circuit.n_qubits, circuit.n_layers, circuit.observables, noise, circuit.entangle)

    def _gate(self, unitaries: np.ndarray) -> np.ndarray:
        """One-qubit gates ``(..., 2, 2)`` followed by their noise, as superoperators ``(..., 4, 4)``."""
        return self._after1 @ unitary_superop(unitaries)

    def _variational(self, var_angles: np.ndarray) -> np.ndarray:
        """Fused RX, RY, RZ (each with its noise) per layer and qubit, ``(L+1, n, 4, 4)``."""
        if self._memo_var is not None and self._memo_angles is not None \
                and np.array_equal(var_angles, self._memo_angles):
            return self._memo_var
        a, b, c = var_angles[..., 0], var_angles[..., 1], var_angles[..., 2]
        fused = self._gate(rz(c)) @ self._gate(ry(b)) @ self._gate(rx(a))
        self._memo_angles, self._memo_var = var_angles.copy(), fused
        return fused

    def density_matrices(self, var_angles: np.ndarray, enc_angles: np.ndarray) -> np.ndarray:
        """Final states ``(B, N, N)`` for ``var_angles`` ``(L+1, n, 3)`` and ``enc_angles`` ``(B, L, n)``."""
        return _unpair(self._evolve(var_angles, enc_angles), self.n_qubits)

    def _evolve(self, var_angles: np.ndarray, enc_angles: np.ndarray) -> np.ndarray:
        """The final state in the paired layout ``(B, 4**n)`` (see ``_sweep``)."""
        n, n_layers = self.n_qubits, self.n_layers
        if var_angles.shape != (n_layers + 1, n, 3) or enc_angles.ndim != 3 or enc_angles.shape[1:] != (n_layers, n):
            raise ValueError(f"angles must have shapes ({n_layers + 1}, {n}, 3) and (B, {n_layers}, {n}), "
                             f"got {var_angles.shape} and {enc_angles.shape}")
        batch = enc_angles.shape[0]
        variational = self._variational(var_angles)
        encoding = self._gate(rx(enc_angles))  # (B, L, n, 4, 4)
        state = np.zeros((batch, 4**n), dtype=complex)
        state[:, 0] = 1.0
        ring = [self._cz if (q, (q + 1) % n) in self._pairs else None for q in range(n)]
        for layer in range(n_layers):
            state = self._sweep(state, list(variational[layer]), 1)
            state = self._sweep(state, ring, 2)
            state = self._sweep(state, [encoding[:, layer, q] for q in range(n)], 1)
        return self._sweep(state, list(variational[n_layers]), 1)

    @staticmethod
    def _sweep(state: np.ndarray, superops: list, width: int) -> np.ndarray:
        """Apply ``superops[q]`` to qubits ``q .. q + width - 1 (mod n)`` for q = 0 .. n-1, in order.

        The state is kept in the paired layout: one axis of size 4 per qubit, (row bit, column
        bit), qubit 0 first. The operator of step q meets its qubits as the leading axes; then
        the leading axis moves to the end, so after n steps the order is back. Every step is one
        matrix product and one 2-D transpose, whatever the qubit: no strided gathers.
        """
        batch = state.shape[0]
        for op in superops:
            if op is not None:
                block = state.reshape(batch, 4**width, -1)
                state = np.matmul(op if op.ndim == 2 else op, block)
            state = np.ascontiguousarray(state.reshape(batch, 4, -1).transpose(0, 2, 1)).reshape(batch, -1)
        return state

    def probabilities(self, var_angles: np.ndarray, enc_angles: np.ndarray) -> np.ndarray:
        """Probabilities of the bitstrings read out, readout error included, ``(B, N)``."""
        probs = np.clip(_paired_diagonal(self._evolve(var_angles, enc_angles), self.n_qubits).real, 0.0, None)
        flip = self.noise.readout
        if flip:
            n, batch = self.n_qubits, probs.shape[0]
            confusion = np.array([[1.0 - flip, flip], [flip, 1.0 - flip]])
            tensor = probs.reshape((batch,) + (2,) * n)
            for q in range(n):
                tensor = np.moveaxis(np.tensordot(confusion, tensor, axes=([1], [1 + q])), 0, 1 + q)
            probs = tensor.reshape(batch, self.dim)
        return probs / probs.sum(axis=1, keepdims=True)

    def expectations(self, var_angles: np.ndarray, enc_angles: np.ndarray) -> np.ndarray:
        """Exact expectations of the observables as read out (infinitely many shots), ``(B, A)``."""
        return self.probabilities(var_angles, enc_angles) @ self._obs

    def sampled_expectations(self, var_angles: np.ndarray, enc_angles: np.ndarray, shots: int,
                             rng: np.random.Generator) -> np.ndarray:
        """Expectations estimated from ``shots`` measurements per sample (exact if 0)."""
        probs = self.probabilities(var_angles, enc_angles)
        if shots <= 0:
            return probs @ self._obs
        counts = np.stack([rng.multinomial(shots, p) for p in probs])
        return (counts @ self._obs) / shots


_noisy_circuits: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def noisy_q_values(qfunction: Any, obs: np.ndarray, noise: NoiseModel | None, shots: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Q-values of a ``QuantumQ`` for one observation ``(D,)`` or a batch, each circuit run
    under ``noise`` and read out from ``shots`` measurements (exact expectations if 0).

    Without noise (``None`` or all rates 0) this is the Q-function's own exact or sampled
    path, so the answers are those of the noiseless build, bit for bit.
    """
    if noise is None or noise.is_ideal:
        return qfunction.sampled_q_values(obs, shots, rng)
    if getattr(qfunction, "kind", None) != "quantum":
        raise ValueError(f"noise is simulated for the quantum circuit only, not a {getattr(qfunction, 'kind', '?')} model")
    cached = _noisy_circuits.get(qfunction)
    if cached is None or cached.noise != noise:
        cached = _noisy_circuits[qfunction] = NoisyCircuit.of(qfunction.circuit, noise)
    return qfunction.estimated_q_values(obs, lambda phi, angles: cached.sampled_expectations(phi, angles, shots, rng))
