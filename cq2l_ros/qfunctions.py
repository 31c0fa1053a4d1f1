"""Q-functions with one interface: quantum (paper ansatz), single-qubit, classical MLP.

Every Q-function maps a batch of observations ``(B, D)`` to Q-values ``(B, A)``, keeps its
trainable parameters as named float64 arrays in ``params``, and gives exact gradients of a
loss from ``dL/dQ`` via ``forward(obs, keep=True)`` followed by ``backward(cache, dq)``.
``architecture()`` plus ``params`` is everything a checkpoint needs to rebuild it.

Every Q-function may carry a fixed ``input_scale`` (one factor per input, not trained): the
task's scaling (``task.TaskSpec.input_scale``), applied to the observation before anything
else, so callers always pass observations in the task's own units.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np

from cq2l_ros.quantum import FINAL_GATES, LAYER_GATES, ReuploadingCircuit, SingleQubitCircuit
from cq2l_ros.quantum.single_qubit import READOUTS
from cq2l_ros.task import ENCODINGS, TaskSpec, preset, upload_map

__all__ = ["ENCODINGS", "MLPQ", "QFunction", "QuantumEnsemble", "QuantumQ", "SingleQubitQ", "build_qfunction",
           "make_qfunction"]


class QFunction(ABC):
    """Common interface of all Q-functions."""

    kind: str = ""
    obs_dim: int
    n_actions: int
    params: dict[str, np.ndarray]
    #: Fixed per-input factors applied before anything else (``None``: none).
    input_scale: np.ndarray | None = None

    @abstractmethod
    def forward(self, obs: np.ndarray, keep: bool = False) -> tuple[np.ndarray, Any]:
        """Q-values ``(B, A)`` and, with ``keep``, a cache for ``backward``."""

    @abstractmethod
    def backward(self, cache: Any, dq: np.ndarray, wrt_inputs: bool = False) -> dict[str, np.ndarray]:
        """Gradients of ``sum(dq * Q)`` for every parameter (and ``"obs"`` if ``wrt_inputs``)."""

    @abstractmethod
    def architecture(self) -> dict[str, Any]:
        """A JSON-ready description of everything but the parameter values."""

    @abstractmethod
    def lr_group(self, name: str) -> str:
        """The learning-rate group of parameter ``name``."""

    def forward_update(
        self, obs: np.ndarray, next_obs: np.ndarray, other: QFunction
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Callable[[np.ndarray], dict[str, np.ndarray]]]:
        """The passes of one double-Q update: ``Q(s)``, ``Q(s')``, ``other``'s ``Q(s')`` and
        ``gradients(dq)``, the parameter gradients of ``sum(dq * Q(s))``.

        Here one pass over s and s' together (one sweep costs less than two) and another of
        ``other``; no gradient flows through the s' half.
        """
        both, cache = self.forward(np.concatenate([obs, next_obs]), keep=True)
        n = obs.shape[0]

        def gradients(dq: np.ndarray) -> dict[str, np.ndarray]:
            return self.backward(cache, np.concatenate([dq, np.zeros_like(dq)]))

        return both[:n], both[n:], other.forward(next_obs)[0], gradients

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values of a batch ``(B, D)`` or of one observation ``(D,)`` (then ``(A,)``)."""
        obs = np.asarray(obs, dtype=float)
        if obs.ndim == 1:
            return self.forward(obs[None])[0][0]
        return self.forward(obs)[0]

    def sampled_q_values(self, obs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
        """Q-values read out from ``shots`` measurements per observable (exact if 0).

        Classical Q-functions have nothing to sample and return exact values.
        """
        return self.q_values(obs)

    @property
    def num_parameters(self) -> int:
        """Total number of trainable scalars."""
        return int(sum(p.size for p in self.params.values()))

    def copy(self) -> QFunction:
        """An independent Q-function with the same architecture and parameter values."""
        return build_qfunction(self.architecture(), {k: v.copy() for k, v in self.params.items()})

    def set_input_scale(self, scale: np.ndarray | None) -> None:
        """Fix the per-input factors (``None`` or all ones: no scaling); ``ValueError`` if malformed."""
        if scale is not None:
            scale = np.array(scale, dtype=float)
            if scale.shape != (self.obs_dim,) or not np.all(np.isfinite(scale)) or not np.all(scale > 0):
                raise ValueError(f"input_scale must be {self.obs_dim} positive finite numbers, got {scale.tolist()}")
            if np.all(scale == 1.0):
                scale = None
        self.input_scale = scale

    def _scaled(self, obs: np.ndarray) -> np.ndarray:
        """Observations ``(B, D)`` times ``input_scale``."""
        return obs if self.input_scale is None else obs * self.input_scale

    def _scale_description(self, arch: dict[str, Any]) -> dict[str, Any]:
        """``arch`` with ``input_scale`` when there is one (absent means none, as in version-1 files)."""
        if self.input_scale is not None:
            arch["input_scale"] = self.input_scale.tolist()
        return arch

    def set_params(self, params: dict[str, np.ndarray]) -> None:
        """Replace the parameter values (names and shapes must match)."""
        for name, value in params.items():
            if name not in self.params or self.params[name].shape != np.shape(value):
                raise ValueError(f"parameter {name!r} does not fit this {self.kind} Q-function")
        for name, value in params.items():
            self.params[name] = np.array(value, dtype=float)

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"observations must have shape (B, {self.obs_dim}), got {obs.shape}")
        return obs


class QuantumQ(QFunction):
    """The paper's ansatz: Q(s, a) = <O_a> * nu_a with RX(lam * s) re-uploading.

    Parameters: ``lam`` (L, n) input scaling, ``phi`` (L+1, n, 3) variational angles of
    RX, RY, RZ, ``nu`` (A,) output scaling. Initialisation: phi ~ U[0, pi) from ``seed``,
    lam = 1, nu = 1. With ``encoding="arctan"`` the encoding angle is arctan(lam * s).
    ``backend`` picks the simulator (``quantum.backend``; default: the selected one).
    ``obs_dim`` other than ``n_qubits``: layer ``l`` uploads input group ``l mod k``
    (``task.upload_map``); the paper's circuits have one input per qubit.
    """

    kind = "quantum"

    def __init__(
        self,
        n_qubits: int,
        n_layers: int,
        observables: list[list[int]],
        encoding: str = "linear",
        seed: int = 0,
        backend: str | None = None,
        obs_dim: int | None = None,
        input_scale: np.ndarray | None = None,
    ) -> None:
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
        self.circuit = ReuploadingCircuit(n_qubits, n_layers, observables, backend=backend)
        self.encoding = encoding
        self.obs_dim = n_qubits if obs_dim is None else int(obs_dim)
        #: One input per qubit in every layer (the paper's circuits; the compiled kernels' case).
        self.direct = self.obs_dim == n_qubits
        #: ``(L, n)`` input index each encoding rotation uploads (-1: none), ``task.upload_map``.
        self.uploads = upload_map(self.obs_dim, n_qubits, n_layers)
        if not np.all(np.isin(np.arange(self.obs_dim), self.uploads)):
            raise ValueError(f"{self.obs_dim} inputs on {n_qubits} qubits need more than {n_layers} layers")
        self.n_actions = len(observables)
        self.set_input_scale(input_scale)
        rng = np.random.default_rng(seed)
        shapes = self.parameter_shapes(n_qubits, n_layers, self.n_actions)
        self.params = {
            "lam": np.ones(shapes["lam"]),
            "phi": rng.uniform(0.0, np.pi, size=shapes["phi"]),
            "nu": np.ones(shapes["nu"]),
        }

    @staticmethod
    def parameter_shapes(n_qubits: int, n_layers: int, n_actions: int) -> dict[str, tuple[int, ...]]:
        """The shape of every parameter, computed without building anything."""
        return {"lam": (n_layers, n_qubits), "phi": (n_layers + 1, n_qubits, 3), "nu": (n_actions,)}

    @classmethod
    def for_env(cls, env_id: str, n_layers: int | None = None, **kwargs: Any) -> QuantumQ:
        """The paper's circuit for ``env_id`` (the preset task of ``task.preset``)."""
        return cls.for_task(preset(env_id), n_layers, **kwargs)

    @classmethod
    def for_task(cls, task: TaskSpec, n_layers: int | None = None, **kwargs: Any) -> QuantumQ:
        """The circuit of ``task`` (qubits, layers, observables, inputs, scaling); ``n_layers``
        and an ``encoding`` keyword override the task's.
        """
        kwargs.setdefault("encoding", task.encoding)
        layers = task.n_layers if n_layers is None else n_layers
        return cls(task.n_qubits, layers, [list(o) for o in task.observables], obs_dim=task.obs_dim,
                   input_scale=task.scale_array(), **kwargs)

    def layer_inputs(self, obs: np.ndarray) -> np.ndarray:
        """The input each encoding rotation uploads, ``(B, L, n)``, of scaled observations ``(B, D)``
        (0 where a rotation uploads nothing).
        """
        padded = np.concatenate([obs, np.zeros((obs.shape[0], 1))], axis=1)  # index -1: the zero column
        return padded[:, self.uploads]

    def encoding_angles(self, obs: np.ndarray) -> np.ndarray:
        """The encoding RX angles ``(B, L, n)`` of observations ``(B, D)`` in the task's units:
        ``lam * s`` (``s`` scaled by ``input_scale``), or its arctan.
        """
        obs = self._scaled(obs)
        if self.direct:
            angles = self.params["lam"][None] * obs[:, None, :]  # (B, L, n)
        else:
            angles = self.params["lam"][None] * self.layer_inputs(obs)
        return np.arctan(angles) if self.encoding == "arctan" else angles

    def forward(self, obs: np.ndarray, keep: bool = False) -> tuple[np.ndarray, Any]:
        obs = self._check_obs(obs)
        expectations, cache = self.circuit.forward(self.params["phi"], self.encoding_angles(obs), keep)
        q = expectations * self.params["nu"]
        return q, ((obs, expectations, cache) if keep else None)

    def forward_update(
        self, obs: np.ndarray, next_obs: np.ndarray, other: QFunction
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Callable[[np.ndarray], dict[str, np.ndarray]]]:
        kernels = self.circuit.kernels
        if (kernels is None or not self.direct or not isinstance(other, QuantumQ)
                or other._shape_key() != self._shape_key()):
            return super().forward_update(obs, next_obs, other)
        # Compiled: all three passes in one stacked sweep, the backward sweep over s only
        # (the kernels take the scaled observations).
        obs, next_obs = self._scaled(self._check_obs(obs)), self._scaled(self._check_obs(next_obs))
        if next_obs.shape != obs.shape:
            raise ValueError(f"next_obs {next_obs.shape} must have the shape of obs {obs.shape}")
        arctan = self.encoding == "arctan"
        c, p = self.circuit, self.params
        q_s, q_next_x, q_next_y, expectations, gates, states = kernels.q_update_forward(
            p["phi"], p["lam"], p["nu"], other.params["phi"], other.params["lam"], other.params["nu"],
            np.ascontiguousarray(obs), np.ascontiguousarray(next_obs), arctan, c.cz_diagonal, c.observable_signs)

        def gradients(dq: np.ndarray) -> dict[str, np.ndarray]:
            d_phi, d_lam, d_nu = kernels.q_backward(p["phi"], gates, states, c.cz_diagonal, c.observable_signs,
                                                    np.ascontiguousarray(dq, dtype=float), p["nu"], p["lam"], obs,
                                                    arctan, expectations)
            return {"lam": d_lam, "phi": d_phi, "nu": d_nu}

        return q_s, q_next_x, q_next_y, gradients

    def _shape_key(self) -> tuple:
        c = self.circuit
        scale = None if self.input_scale is None else tuple(self.input_scale)
        return c.n_qubits, c.n_layers, c.observables, c.entangle, self.encoding, self.obs_dim, scale

    def sampled_q_values(self, obs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
        if shots <= 0:
            return self.q_values(obs)
        return self.estimated_q_values(
            obs, lambda phi, angles: self.circuit.sampled_expectations(phi, angles, shots, rng))

    def estimated_q_values(self, obs: np.ndarray, expectations: Callable[[np.ndarray, np.ndarray], np.ndarray]
                           ) -> np.ndarray:
        """Q-values from ``expectations(phi, encoding_angles) -> (B, n_observables)``, an
        estimate of the circuit's readout (sampled, noisy, ...); NaN where ``lam * s``
        overflows (no distribution to estimate).
        """
        obs = np.asarray(obs, dtype=float)
        batch = self._check_obs(obs[None] if obs.ndim == 1 else obs)
        angles = self.encoding_angles(batch)
        if not np.all(np.isfinite(angles)):
            q = np.full((batch.shape[0], self.n_actions), np.nan)
        else:
            q = expectations(self.params["phi"], angles) * self.params["nu"]
        return q[0] if obs.ndim == 1 else q

    def backward(self, cache: Any, dq: np.ndarray, wrt_inputs: bool = False) -> dict[str, np.ndarray]:
        obs, expectations, circuit_cache = cache
        nu = self.params["nu"]
        d_var, d_enc = self.circuit.backward(circuit_cache, dq * nu)
        lam, scaled = self.params["lam"], self._scaled(obs)
        if self.encoding == "arctan":
            angles = lam[None] * (scaled[:, None, :] if self.direct else self.layer_inputs(scaled))
            d_enc = d_enc / (1.0 + angles**2)
        if self.direct:
            d_lam = np.einsum("bln,bn->ln", d_enc, scaled)
        else:
            d_lam = np.einsum("bln,bln->ln", d_enc, self.layer_inputs(scaled))
        grads = {
            "lam": d_lam,
            "phi": d_var,
            "nu": np.sum(dq * expectations, axis=0),
        }
        if wrt_inputs:
            per_rotation = d_enc * lam[None]  # (B, L, n): d loss / d uploaded input
            if self.direct:
                d_obs = per_rotation.sum(axis=1)
            else:
                d_obs = np.zeros((obs.shape[0], self.obs_dim + 1))
                np.add.at(d_obs, (slice(None), self.uploads), per_rotation)  # type: ignore[arg-type]  # numpy's stubs
                d_obs = d_obs[:, :-1]
            grads["obs"] = d_obs if self.input_scale is None else d_obs * self.input_scale
        return grads

    def architecture(self) -> dict[str, Any]:
        c = self.circuit
        arch = {
            "kind": self.kind,
            "n_qubits": c.n_qubits,
            "n_layers": c.n_layers,
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "observables": [list(o) for o in c.observables],
            "encoding": self.encoding,
            "layer_gates": list(LAYER_GATES),
            "final_gates": list(FINAL_GATES),
            "entangler": "CZ ring: (q, q+1 mod n); one CZ for 2 qubits; none for 1",
            "readout": "Q[a] = nu[a] * <prod_{q in observables[a]} Z_q>",
            "qubit_order": "qubit 0 is the most significant bit",
        }
        if not self.direct:
            arch["upload"] = (f"layer l uploads inputs (l mod {self._upload_groups}) * {c.n_qubits} + q on qubit q "
                              f"(none past input {self.obs_dim - 1})")
        return self._scale_description(arch)

    @property
    def _upload_groups(self) -> int:
        return int(np.ceil(self.obs_dim / self.circuit.n_qubits))

    def lr_group(self, name: str) -> str:
        return name


class SingleQubitQ(QFunction):
    """A single-qubit re-uploading circuit (after Hsiao et al. 2022).

    For each layer l and each input feature d, in order: RY(phi[l,d,0]), RZ(phi[l,d,1]),
    then RX(lam[l,d] * s_d); after the layers a final RY(phi_out[0]) RZ(phi_out[1]).
    Q(s, a) = nu_a * <P_a> with P = (Z, X, Y)[a], so at most three actions.
    Initialisation: phi ~ U[0, pi) from ``seed``, lam = 1, nu = 1.
    """

    kind = "single_qubit"

    def __init__(self, obs_dim: int, n_actions: int, n_layers: int = 5, seed: int = 0,
                 input_scale: np.ndarray | None = None) -> None:
        if n_layers < 1:
            raise ValueError(f"n_layers must be >= 1, got {n_layers}")
        self.obs_dim, self.n_actions, self.n_layers = obs_dim, n_actions, n_layers
        axes = ["Y", "Z", "X"] * (n_layers * obs_dim) + ["Y", "Z"]
        self.circuit = SingleQubitCircuit(axes, n_actions)
        rng = np.random.default_rng(seed)
        shapes = self.parameter_shapes(obs_dim, n_actions, n_layers)
        self.params = {
            "lam": np.ones(shapes["lam"]),
            "phi": rng.uniform(0.0, np.pi, size=shapes["phi"]),
            "phi_out": rng.uniform(0.0, np.pi, size=shapes["phi_out"]),
            "nu": np.ones(shapes["nu"]),
        }
        self.set_input_scale(input_scale)

    @staticmethod
    def parameter_shapes(obs_dim: int, n_actions: int, n_layers: int) -> dict[str, tuple[int, ...]]:
        """The shape of every parameter, computed without building anything."""
        return {"lam": (n_layers, obs_dim), "phi": (n_layers, obs_dim, 2), "phi_out": (2,), "nu": (n_actions,)}

    @classmethod
    def for_env(cls, env_id: str, n_layers: int | None = None, **kwargs: Any) -> SingleQubitQ:
        """The single-qubit circuit sized for ``env_id``."""
        return cls.for_task(preset(env_id), n_layers, **kwargs)

    @classmethod
    def for_task(cls, task: TaskSpec, n_layers: int | None = None, **kwargs: Any) -> SingleQubitQ:
        """The single-qubit circuit sized for ``task`` (its inputs, actions, depth and scaling)."""
        layers = task.n_layers if n_layers is None else n_layers
        return cls(task.obs_dim, task.n_actions, layers, input_scale=task.scale_array(), **kwargs)

    def sampled_q_values(self, obs: np.ndarray, shots: int, rng: np.random.Generator) -> np.ndarray:
        if shots <= 0:
            return self.q_values(obs)
        obs = np.asarray(obs, dtype=float)
        batch = self._scaled(self._check_obs(obs[None] if obs.ndim == 1 else obs))
        exact = self.circuit.forward(self._angles(batch))[0]
        if not np.all(np.isfinite(exact)):  # lam * s overflowed: no distribution to sample from
            return exact[0] if obs.ndim == 1 else exact
        # Each readout axis is its own measurement setting: shots outcomes of +1 w.p. (1+<P>)/2.
        plus = rng.binomial(shots, np.clip((1.0 + exact) / 2.0, 0.0, 1.0))
        q = (2.0 * plus / shots - 1.0) * self.params["nu"]
        return q[0] if obs.ndim == 1 else q

    def _angles(self, obs: np.ndarray) -> np.ndarray:
        batch = obs.shape[0]
        enc = self.params["lam"][None] * obs[:, None, :]  # (B, L, D)
        phi = np.broadcast_to(self.params["phi"][None], (batch,) + self.params["phi"].shape)
        body = np.concatenate([phi, enc[..., None]], axis=-1).reshape(batch, -1)
        tail = np.broadcast_to(self.params["phi_out"][None], (batch, 2))
        return np.concatenate([body, tail], axis=1)

    def forward(self, obs: np.ndarray, keep: bool = False) -> tuple[np.ndarray, Any]:
        obs = self._scaled(self._check_obs(obs))  # the cache keeps the scaled inputs
        expectations, cache = self.circuit.forward(self._angles(obs), keep)
        q = expectations * self.params["nu"]
        return q, ((obs, expectations, cache) if keep else None)

    def backward(self, cache: Any, dq: np.ndarray, wrt_inputs: bool = False) -> dict[str, np.ndarray]:
        obs, expectations, circuit_cache = cache
        d_angles = self.circuit.backward(circuit_cache, dq * self.params["nu"])
        batch = obs.shape[0]
        body = d_angles[:, :-2].reshape(batch, self.n_layers, self.obs_dim, 3)
        grads = {
            "lam": np.einsum("bld,bd->ld", body[..., 2], obs),
            "phi": body[..., :2].sum(axis=0),
            "phi_out": d_angles[:, -2:].sum(axis=0),
            "nu": np.sum(dq * expectations, axis=0),
        }
        if wrt_inputs:
            d_obs = np.einsum("bld,ld->bd", body[..., 2], self.params["lam"])
            grads["obs"] = d_obs if self.input_scale is None else d_obs * self.input_scale
        return grads

    def architecture(self) -> dict[str, Any]:
        return self._scale_description({
            "kind": self.kind,
            "n_qubits": 1,
            "n_layers": self.n_layers,
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "layer_gates": ["RY", "RZ", "ENC_RX"],
            "final_gates": ["RY", "RZ"],
            "readouts": list(READOUTS[: self.n_actions]),
            "readout": "Q[a] = nu[a] * <readouts[a]>",
        })

    def lr_group(self, name: str) -> str:
        return "phi" if name == "phi_out" else name


class MLPQ(QFunction):
    """A classical ReLU MLP; ``MLPQ(4, 2, (5, 5))`` is the paper's 67-parameter 4-5-5-2 net.

    Initialisation as torch.nn.Linear: weights and biases ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    """

    kind = "mlp"

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...] = (5, 5), seed: int = 0,
                 input_scale: np.ndarray | None = None) -> None:
        self.obs_dim, self.n_actions, self.hidden = obs_dim, n_actions, tuple(int(h) for h in hidden)
        rng = np.random.default_rng(seed)
        self.params = {}
        for name, shape in self.parameter_shapes(obs_dim, n_actions, self.hidden).items():
            if name.startswith("W"):
                bound = 1.0 / np.sqrt(shape[0])  # fan-in of this layer, shared by its bias
            self.params[name] = rng.uniform(-bound, bound, size=shape)
        self.set_input_scale(input_scale)

    @staticmethod
    def parameter_shapes(obs_dim: int, n_actions: int, hidden: tuple[int, ...]) -> dict[str, tuple[int, ...]]:
        """The shape of every parameter (``W0, b0, W1, b1, ...``), computed without building anything."""
        sizes = (obs_dim,) + tuple(hidden) + (n_actions,)
        shapes: dict[str, tuple[int, ...]] = {}
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            shapes[f"W{i}"] = (fan_in, fan_out)
            shapes[f"b{i}"] = (fan_out,)
        return shapes

    @classmethod
    def for_env(cls, env_id: str, hidden: tuple[int, ...] = (5, 5), **kwargs: Any) -> MLPQ:
        """An MLP sized for ``env_id``."""
        return cls.for_task(preset(env_id), hidden, **kwargs)

    @classmethod
    def for_task(cls, task: TaskSpec, hidden: tuple[int, ...] = (5, 5), **kwargs: Any) -> MLPQ:
        """An MLP sized for ``task`` (its inputs, actions and scaling)."""
        return cls(task.obs_dim, task.n_actions, hidden, input_scale=task.scale_array(), **kwargs)

    @property
    def n_linear(self) -> int:
        """Number of affine layers."""
        return len(self.hidden) + 1

    def forward(self, obs: np.ndarray, keep: bool = False) -> tuple[np.ndarray, Any]:
        x = self._scaled(self._check_obs(obs))
        inputs = []
        for i in range(self.n_linear):
            inputs.append(x)
            x = x @ self.params[f"W{i}"] + self.params[f"b{i}"]
            if i < self.n_linear - 1:
                x = np.maximum(x, 0.0)
        return x, (inputs if keep else None)

    def backward(self, cache: Any, dq: np.ndarray, wrt_inputs: bool = False) -> dict[str, np.ndarray]:
        grads: dict[str, np.ndarray] = {}
        delta = dq
        for i in range(self.n_linear - 1, -1, -1):
            x = cache[i]
            grads[f"W{i}"] = x.T @ delta
            grads[f"b{i}"] = delta.sum(axis=0)
            delta = delta @ self.params[f"W{i}"].T
            if i > 0:
                delta = delta * (x > 0)
        if wrt_inputs:
            grads["obs"] = delta if self.input_scale is None else delta * self.input_scale
        return grads

    def architecture(self) -> dict[str, Any]:
        return self._scale_description({
            "kind": self.kind,
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "hidden": list(self.hidden),
            "activation": "relu",
        })

    def lr_group(self, name: str) -> str:
        return "weights"


def build_qfunction(architecture: dict[str, Any], params: dict[str, np.ndarray] | None = None) -> QFunction:
    """Rebuild a Q-function from ``architecture()`` (and set ``params`` if given)."""
    kind = architecture.get("kind")
    scale = architecture.get("input_scale")
    if kind == "quantum":
        q: QFunction = QuantumQ(
            int(architecture["n_qubits"]),
            int(architecture["n_layers"]),
            [list(map(int, o)) for o in architecture["observables"]],
            encoding=str(architecture.get("encoding", "linear")),
            obs_dim=int(architecture.get("obs_dim", architecture["n_qubits"])),
            input_scale=scale,
        )
    elif kind == "single_qubit":
        q = SingleQubitQ(int(architecture["obs_dim"]), int(architecture["n_actions"]), int(architecture["n_layers"]),
                         input_scale=scale)
    elif kind == "mlp":
        q = MLPQ(int(architecture["obs_dim"]), int(architecture["n_actions"]), tuple(architecture["hidden"]),
                 input_scale=scale)
    else:
        raise ValueError(f"unknown Q-function kind {kind!r}; known: quantum, single_qubit, mlp")
    if params is not None:
        missing = set(q.params) - set(params)
        if missing:
            raise ValueError(f"parameters missing for a {kind} Q-function: {sorted(missing)}")
        q.set_params({k: params[k] for k in q.params})
    return q


def make_qfunction(kind: str, task: TaskSpec | str, seed: int = 0, n_layers: int | None = None,
                   encoding: str | None = None, hidden: tuple[int, ...] = (5, 5)) -> QFunction:
    """A fresh Q-function of ``kind`` ("quantum", "single_qubit", "mlp") for ``task`` (a
    ``TaskSpec``, or a gym env id for its preset); ``n_layers``/``encoding`` override the task's.
    """
    if isinstance(task, str):
        task = preset(task)
    if kind == "quantum":
        return QuantumQ.for_task(task, n_layers, encoding=encoding or task.encoding, seed=seed)
    if kind == "single_qubit":
        return SingleQubitQ.for_task(task, n_layers, seed=seed)
    if kind == "mlp":
        return MLPQ.for_task(task, hidden, seed=seed)
    raise ValueError(f"unknown Q-function kind {kind!r}; known: quantum, single_qubit, mlp")


class QuantumEnsemble:
    """The mean Q-values of several ``QuantumQ`` of one architecture, evaluated together.

    For serving a fixed policy one observation at a time, where every numpy call counts:
    each layer's unitaries are folded into one ``N x N`` matrix per member once; with the
    linear encoding all encoding phases of all members come from one matrix-vector product
    (their exponents are linear in s); all members advance in one stacked product per layer;
    the readout scales and the mean over members are folded into one matrix.
    """

    def __init__(self, members: list[QuantumQ]) -> None:
        first_arch = members[0].architecture()
        if any(m.architecture() != first_arch for m in members):
            raise ValueError("ensemble members must share one architecture")
        self._input_scale = members[0].input_scale
        # Inputs re-uploaded in groups (more inputs than qubits): each layer's inputs first.
        self._layer_inputs = None if members[0].direct else members[0].layer_inputs
        circuit = members[0].circuit
        n_members, dim = len(members), circuit.dim
        firsts, folded = zip(*(m.circuit.serving_operators(m.params["phi"]) for m in members))
        self._first = np.stack(firsts)[:, None, :]  # (M, 1, N)
        self._ops = np.ascontiguousarray(np.stack(folded, axis=1))  # (L, M, N, N)
        lam = np.stack([m.params["lam"] for m in members])  # (M, L, n)
        self._lam = lam
        self._z = circuit.z_signs  # (n, N)
        # exponent[m, l, j] = -1/2 sum_q lam[m, l, q] s_q z[q, j]  =  s @ exponent_map
        self._exponent_map = np.ascontiguousarray(
            (-0.5 * lam[..., None] * self._z[None, None]).transpose(2, 1, 0, 3)  # (n, L, M, N)
        ).reshape(circuit.n_qubits, -1)
        nu = np.stack([m.params["nu"] for m in members])  # (M, A)
        self._readout = (circuit.observable_signs[None] * nu[:, None, :] / n_members).reshape(n_members * dim, -1)
        self._arctan = members[0].encoding == "arctan"
        self._shape = (circuit.n_layers, n_members, 1, dim)
        self.obs_dim, self.n_actions = members[0].obs_dim, members[0].n_actions
        self._kernels = circuit.kernels if self._layer_inputs is None else None
        if self._kernels is not None:  # compiled: one call per answer, gate by gate
            self._units = self._kernels.rotations(np.stack([m.params["phi"] for m in members]))
            self._readout_members = np.ascontiguousarray(self._readout.reshape(n_members, dim, -1))
            self._cz = np.ascontiguousarray(circuit._cz)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Mean Q-values ``(A,)`` of one observation ``(D,)``."""
        obs = np.asarray(obs, dtype=float)
        if self._input_scale is not None:
            obs = obs * self._input_scale
        if self._kernels is not None:
            return self._kernels.serve(self._units, self._lam, self._readout_members, obs, self._cz, self._arctan)
        if self._layer_inputs is not None:  # (L, n) inputs of each rotation
            angles = self._lam * self._layer_inputs(obs[None])[0]
            angles = np.arctan(angles) if self._arctan else angles
            exponent = (-0.5 * (angles @ self._z)).transpose(1, 0, 2)
        elif self._arctan:
            angles = np.arctan(self._lam * obs)  # (M, L, n)
            exponent = (-0.5 * (angles @ self._z)).transpose(1, 0, 2)
        else:
            exponent = obs @ self._exponent_map
        phases = np.exp(1j * exponent).reshape(self._shape)  # (L, M, 1, N)
        state = self._first
        for phase, op in zip(phases, self._ops):
            state = np.matmul(phase * state, op)
        probs = (state.conj() * state).real.reshape(1, -1)
        return (probs @ self._readout)[0]
