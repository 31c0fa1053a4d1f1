"""The task spec: everything the package needs to know about one control task.

A task is the observation length ``obs_dim``, the number of discrete actions ``n_actions``,
the circuit that reads them (``n_qubits``, ``n_layers``, ``observables``, ``encoding``) and the
``input_scale`` applied to each input before it is encoded. The three gymnasium tasks are
presets (``preset(env_id)``: exactly the paper's circuits, ``envs.ENVS`` holds their data); any
other task — a robot's — comes from a YAML file, node parameters, a bag's metadata, or just
the two numbers (``task_for(obs_dim, n_actions)``).

A task file (YAML; only ``obs_dim`` and ``n_actions`` are required)::

    name: my_robot            # free text (default "task")
    obs_dim: 7
    n_actions: 5
    n_qubits: 7               # default: obs_dim, at most 8
    n_layers: 5               # default 5
    observables: [[0], [1], [2], [3], [4]]   # default: the rule below (or: blocks, ring)
    encoding: linear          # linear: RX(lam*s); arctan: RX(arctan(lam*s))
    input_scale: data         # data (default): 1/(3 std) of each input over the training data;
                              # none: no scaling; or one positive number per input
    preset: CartPole-v0       # instead of all of the above: a gym task's spec (keys given override it)

Derived defaults (``task_for``), documented here once:

- **Qubits**: one per input, up to ``MAX_QUBITS`` (8).
- **More inputs than qubits** (``k = ceil(obs_dim / n_qubits)`` groups): the inputs are split
  into groups of ``n_qubits`` (the last padded with nothing), and the encoding layer of layer
  ``l`` uploads group ``l mod k`` (qubit ``q`` gets input ``(l mod k) * n_qubits + q``; a padded
  slot gets no rotation). So each input is re-uploaded every ``k`` layers; ``n_layers`` is
  raised to ``k`` if it is smaller, so every input is uploaded at least once.
- **Observables** (``default_observables``): with at most as many actions as qubits, the
  qubits are split into ``n_actions`` consecutive blocks as equal as possible (the first
  ``n mod n_actions`` blocks one qubit longer) and action ``a`` reads the product of Pauli Z over
  block ``a`` (``block_observables``): 4 qubits and 2 actions read ``Z0 Z1`` and ``Z2 Z3`` (the
  paper's CartPole readout), 6 and 3 read ``Z0 Z1``, ``Z2 Z3``, ``Z4 Z5``, 4 and 3 read ``Z0 Z1``,
  ``Z2``, ``Z3``, as many actions as qubits read ``Z0 .. Z_{n-1}``. With more actions than
  qubits, the ring rule (``ring_observables``): action ``a`` reads the Z product over ``w``
  consecutive qubits of the ring starting at qubit ``a mod n``, with ``w = a // n + 1``: the
  first ``n`` actions read ``Z_0 .. Z_{n-1}``, the next ``n`` the neighbouring pairs
  ``Z_q Z_{q+1}``, then triples, up to all ``n`` qubits (``n * (n - 1) + 1`` distinct observables
  at most; more actions need more qubits); 2 qubits and 3 actions read ``Z0``, ``Z1``, ``Z0 Z1``.
  A task file picks a rule by name (``observables: blocks`` or ``observables: ring``; the ring
  rule for every action count was the default before the blocks) or lists each action's qubits.
- **Input scaling**: for a task that is not a preset, ``input_scale`` is taken from the data
  (``scale_from_data``: ``1 / (3 std)`` of each input, 1 for a constant input), applied before
  the encoding and stored in the checkpoint, so inputs in raw units (metres, rad/s, millimetres)
  start at angles within about +-1 rad (three standard deviations of the data map to 1 rad;
  ``1 / std`` sent a third of the data beyond +-1 rad and its tails past +-pi). Presets use no
  scaling (the paper's circuits). Blocks and ``1 / (3 std)`` were chosen together on validation
  episodes of a simulated cart-pole robot (docs/results/derived-task/).

Every error is a ``TaskError`` (a ``ValueError``) with a one-line message naming the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cq2l_ros.envs import ENVS
from cq2l_ros.fileio import InputFileError
from cq2l_ros.quantum.statevector import MAX_QUBITS

#: Input encodings of the circuit: RX(lam * s) (the paper's runs) or RX(arctan(lam * s)) (Eq. 5).
ENCODINGS = ("linear", "arctan")
#: Layers of a circuit (the paper uses 3 and 5).
MAX_LAYERS = 32
#: Inputs of a task (an MLP's or a single-qubit circuit's input features).
MAX_OBS_DIM = 256
#: Actions of a task (observables of a circuit, outputs of an MLP).
MAX_ACTIONS = 256
#: Layers of a derived circuit unless asked otherwise (the paper's depth).
DEFAULT_LAYERS = 5
#: Largest input scale accepted (a std of 1e-12 in the data's units).
MAX_INPUT_SCALE = 1e12
#: Keys of a task file, in the order ``to_dict`` writes them.
KEYS = ("name", "obs_dim", "n_actions", "n_qubits", "n_layers", "observables", "encoding", "input_scale",
        "max_episode_steps", "solved_return")


class TaskError(ValueError):
    """A task spec that cannot be used; the message (one line) names the key."""


def _brief(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _integer(value: Any, key: str, low: int, high: int, source: str) -> int:
    if type(value) is not int or not low <= value <= high:
        raise TaskError(f"{source}: {key} must be an integer in {low}..{high}, got {_brief(value)}")
    return value


def groups(obs_dim: int, n_qubits: int) -> int:
    """How many groups of ``n_qubits`` inputs the encoding uploads in turn (1 if they fit)."""
    return max(1, math.ceil(obs_dim / n_qubits))


def upload_map(obs_dim: int, n_qubits: int, n_layers: int) -> np.ndarray:
    """``(n_layers, n_qubits)`` input index each encoding rotation uploads, -1 for none: layer
    ``l`` uploads group ``l mod k`` (module docstring). The identity map when ``obs_dim == n_qubits``.
    """
    k = groups(obs_dim, n_qubits)
    index = (np.arange(n_layers)[:, None] % k) * n_qubits + np.arange(n_qubits)[None, :]
    return np.where(index < obs_dim, index, -1)


def ring_observables(n_qubits: int, n_actions: int) -> tuple[tuple[int, ...], ...]:
    """The ring rule (module docstring): Z products over ``a // n + 1`` consecutive qubits of the
    ring from qubit ``a mod n``. ``TaskError`` beyond ``n(n-1)+1`` actions.
    """
    capacity = n_qubits * (n_qubits - 1) + 1
    if n_actions > capacity:
        raise TaskError(f"task: {n_actions} actions need more than {n_qubits} qubits "
                        f"({n_qubits} qubits give {capacity} distinct observables); set n_qubits")
    return tuple(
        tuple(sorted((a % n_qubits + i) % n_qubits for i in range(a // n_qubits + 1)))
        for a in range(n_actions)
    )


def block_observables(n_qubits: int, n_actions: int) -> tuple[tuple[int, ...], ...]:
    """The block rule (module docstring): ``n_actions`` consecutive blocks of qubits, as equal as
    possible, the first ``n_qubits mod n_actions`` one longer. ``TaskError`` for more actions than qubits.
    """
    if n_actions > n_qubits:
        raise TaskError(f"task: observables 'blocks' needs at most one action per qubit, "
                        f"got {n_actions} actions on {n_qubits} qubits")
    size, longer = divmod(n_qubits, n_actions)
    starts = [a * size + min(a, longer) for a in range(n_actions + 1)]
    return tuple(tuple(range(starts[a], starts[a + 1])) for a in range(n_actions))


#: Named observable rules of a task file (``observables: blocks``).
OBSERVABLE_RULES = {"blocks": block_observables, "ring": ring_observables}


def default_observables(n_qubits: int, n_actions: int) -> tuple[tuple[int, ...], ...]:
    """The observable of each derived action (module docstring): the block rule with at most one
    action per qubit, else the ring rule (``TaskError`` beyond its ``n(n-1)+1`` actions).
    """
    if n_actions <= n_qubits:
        return block_observables(n_qubits, n_actions)
    return ring_observables(n_qubits, n_actions)


#: Standard deviations of the data that a derived input scale maps to 1 rad.
SCALE_STDS = 3.0


def scale_from_data(obs: np.ndarray) -> np.ndarray:
    """Per-input scale ``1 / (SCALE_STDS * std)`` over observations ``(N, D)``; 1 where an input
    is constant.
    """
    obs = np.asarray(obs, dtype=float)
    if obs.shape[0] == 0:
        return np.ones(obs.shape[1])
    std = np.std(obs, axis=0)
    tiny = std <= 1e-12 * np.maximum(1.0, np.max(np.abs(obs), axis=0))
    return np.where(tiny, 1.0, 1.0 / (SCALE_STDS * np.where(tiny, 1.0, std)))


@dataclass(frozen=True)
class TaskSpec:
    """One control task: observation, actions, circuit and input scaling (module docstring).

    ``input_scale`` ``None`` means "from the data" (resolved at training time); ``max_episode_steps``
    and ``solved_return`` are the gym task's (``None`` for robots).
    """

    name: str
    obs_dim: int
    n_actions: int
    n_qubits: int
    n_layers: int
    observables: tuple[tuple[int, ...], ...]
    encoding: str = "linear"
    input_scale: tuple[float, ...] | None = None
    max_episode_steps: int | None = None
    solved_return: float | None = None

    def __post_init__(self) -> None:
        self.check("task")

    def check(self, source: str) -> None:
        """``TaskError`` naming ``source`` and the key if any field is out of range."""
        if not isinstance(self.name, str) or not 1 <= len(self.name) <= 100:
            raise TaskError(f"{source}: name must be text of 1..100 characters, got {_brief(self.name)}")
        _integer(self.obs_dim, "obs_dim", 1, MAX_OBS_DIM, source)
        _integer(self.n_actions, "n_actions", 1, MAX_ACTIONS, source)
        n = _integer(self.n_qubits, "n_qubits", 1, MAX_QUBITS, source)
        _integer(self.n_layers, "n_layers", 1, MAX_LAYERS, source)
        if groups(self.obs_dim, n) > self.n_layers:
            raise TaskError(f"{source}: {self.obs_dim} inputs on {n} qubits need at least "
                            f"{groups(self.obs_dim, n)} layers to upload each once, got n_layers {self.n_layers}")
        obs = self.observables
        if not isinstance(obs, tuple) or len(obs) != self.n_actions:
            raise TaskError(f"{source}: observables must list one qubit list per action ({self.n_actions}), "
                            f"got {_brief(obs)}")
        for wires in obs:
            if (not isinstance(wires, tuple) or not all(type(q) is int and 0 <= q < n for q in wires)
                    or len(set(wires)) != len(wires)):
                raise TaskError(f"{source}: observables: {_brief(list(wires) if isinstance(wires, tuple) else wires)} "
                                f"is not a list of distinct qubits in 0..{n - 1}")
        if self.encoding not in ENCODINGS:
            raise TaskError(f"{source}: encoding must be one of {', '.join(ENCODINGS)}, got {_brief(self.encoding)}")
        scale = self.input_scale
        if scale is not None and (
            not isinstance(scale, tuple) or len(scale) != self.obs_dim
            or not all(type(s) is float and 0.0 < s <= MAX_INPUT_SCALE for s in scale)
        ):
            raise TaskError(f"{source}: input_scale must be 'data', 'none' or {self.obs_dim} positive numbers "
                            f"(at most {MAX_INPUT_SCALE:g}), got {_brief(scale)}")
        if self.max_episode_steps is not None:
            _integer(self.max_episode_steps, "max_episode_steps", 1, 10**9, source)
        if self.solved_return is not None and (
            type(self.solved_return) is not float or not math.isfinite(self.solved_return)
        ):
            raise TaskError(f"{source}: solved_return must be a finite number, got {_brief(self.solved_return)}")

    # ---- derived facts -------------------------------------------------------------------

    @property
    def gym_env_id(self) -> str | None:
        """The gymnasium environment this task can be evaluated in (a preset's id), else ``None``."""
        spec = ENVS.get(self.name)
        if spec is None or (spec.obs_dim, spec.n_actions) != (self.obs_dim, self.n_actions):
            return None
        return self.name

    @property
    def is_preset(self) -> bool:
        """Whether this is exactly one of the gym presets."""
        return self.name in ENVS and self == preset(self.name)

    def upload_map(self) -> np.ndarray:
        """``upload_map(obs_dim, n_qubits, n_layers)`` of this task."""
        return upload_map(self.obs_dim, self.n_qubits, self.n_layers)

    def scale_array(self) -> np.ndarray | None:
        """``input_scale`` as an array, ``None`` when it is the identity or still to come from the data."""
        if self.input_scale is None or all(s == 1.0 for s in self.input_scale):
            return None
        return np.array(self.input_scale, dtype=float)

    def with_scale_from(self, obs: np.ndarray) -> TaskSpec:
        """The task with ``input_scale`` resolved from observations ``(N, obs_dim)`` if it is 'data'."""
        if self.input_scale is not None:
            return self
        return replace(self, input_scale=tuple(float(s) for s in scale_from_data(obs)))

    def with_circuit(self, n_layers: int | None = None, encoding: str | None = None) -> TaskSpec:
        """The task with another depth or encoding (``None`` keeps the task's)."""
        return replace(self, n_layers=self.n_layers if n_layers is None else n_layers,
                       encoding=self.encoding if encoding is None else encoding)

    # ---- (de)serialisation ---------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON/YAML-ready; ``from_dict(to_dict())`` gives this task back."""
        return {
            "name": self.name, "obs_dim": self.obs_dim, "n_actions": self.n_actions, "n_qubits": self.n_qubits,
            "n_layers": self.n_layers, "observables": [list(o) for o in self.observables],
            "encoding": self.encoding,
            "input_scale": "data" if self.input_scale is None else list(self.input_scale),
            "max_episode_steps": self.max_episode_steps, "solved_return": self.solved_return,
        }

    @classmethod
    def from_dict(cls, obj: Any, source: str = "task") -> TaskSpec:
        """A task from a mapping (a task file's, a bag's metadata, a checkpoint's); missing
        circuit keys are derived from ``obs_dim`` and ``n_actions`` (``task_for``).
        """
        if not isinstance(obj, dict):
            raise TaskError(f"{source}: a task must be a mapping of {', '.join(KEYS)}, got {type(obj).__name__}")
        unknown = sorted(set(obj) - set(KEYS) - {"preset"}, key=str)
        if unknown:
            raise TaskError(f"{source}: unknown key {_brief(unknown[0])}; known: preset, {', '.join(KEYS)}")
        given = {k: v for k, v in obj.items() if v is not None or k in ("max_episode_steps", "solved_return")}
        if "preset" in given:
            name = given.pop("preset")
            if not isinstance(name, str) or name not in ENVS:
                raise TaskError(f"{source}: preset must be one of {', '.join(ENVS)}, got {_brief(name)}")
            base = preset(name).to_dict()
            base.update(given)
            given = base
        for key in ("obs_dim", "n_actions"):
            if key not in given:
                raise TaskError(f"{source}: missing key '{key}'")
        obs_dim = _integer(given["obs_dim"], "obs_dim", 1, MAX_OBS_DIM, source)
        n_actions = _integer(given["n_actions"], "n_actions", 1, MAX_ACTIONS, source)
        n_qubits = given.get("n_qubits", min(obs_dim, MAX_QUBITS))
        n_qubits = _integer(n_qubits, "n_qubits", 1, MAX_QUBITS, source)
        observables = given.get("observables")
        if observables is None or isinstance(observables, str):
            rule = default_observables if observables is None else OBSERVABLE_RULES.get(observables)
            if rule is None:
                raise TaskError(f"{source}: observables must be a list of qubit lists or one of "
                                f"{', '.join(OBSERVABLE_RULES)}, got {_brief(observables)}")
            try:
                observables = rule(n_qubits, n_actions)
            except TaskError as err:
                raise TaskError(f"{source}: {str(err).removeprefix('task: ')}") from None
        elif not isinstance(observables, list) or not all(isinstance(o, list) for o in observables):
            raise TaskError(f"{source}: observables must be a list of qubit lists, got {_brief(observables)}")
        n_layers = given.get("n_layers", max(DEFAULT_LAYERS, groups(obs_dim, n_qubits)))
        try:
            return cls(
                name=given.get("name", "task"), obs_dim=obs_dim, n_actions=n_actions, n_qubits=n_qubits,
                n_layers=n_layers, observables=tuple(tuple(o) for o in observables),
                encoding=given.get("encoding", "linear"),
                input_scale=_parse_scale(given.get("input_scale", "data"), obs_dim, source),
                max_episode_steps=given.get("max_episode_steps"),
                solved_return=_number(given.get("solved_return"), "solved_return", source),
            )
        except TaskError as err:  # checked as "task": name the source instead
            raise TaskError(f"{source}: {str(err).removeprefix('task: ')}") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> TaskSpec:
        """A task file (module docstring); ``TaskError`` with one line naming the file."""
        from cq2l_ros.yamlio import read_yaml_file  # here: importing the package needs no yaml

        try:
            obj = read_yaml_file(path, "a task file")
        except InputFileError as err:
            raise TaskError(str(err)) from None
        return cls.from_dict(obj, str(path))


def _number(value: Any, key: str, source: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TaskError(f"{source}: {key} must be a number, got {_brief(value)}")
    return float(value)


def _parse_scale(value: Any, obs_dim: int, source: str) -> tuple[float, ...] | None:
    """``input_scale`` of a task file: 'data' -> None, 'none' -> ones, or one number per input."""
    if value == "data":
        return None
    if value == "none":
        return (1.0,) * obs_dim
    if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return tuple(float(v) for v in value)
    raise TaskError(f"{source}: input_scale must be 'data', 'none' or {obs_dim} positive numbers, got {_brief(value)}")


def task_for(obs_dim: int, n_actions: int, name: str = "task", n_layers: int | None = None,
             encoding: str = "linear") -> TaskSpec:
    """The derived task of ``obs_dim`` inputs and ``n_actions`` actions (module docstring)."""
    obj: dict[str, Any] = {"name": name, "obs_dim": obs_dim, "n_actions": n_actions, "encoding": encoding}
    if n_layers is not None:
        obj["n_layers"] = n_layers
    return TaskSpec.from_dict(obj)


def preset(env_id: str) -> TaskSpec:
    """The gym task ``env_id``: the paper's circuit, no input scaling. ``TaskError`` listing the presets."""
    spec = ENVS.get(env_id) if isinstance(env_id, str) else None
    if spec is None:
        raise TaskError(f"unknown environment {env_id!r}; known: {', '.join(ENVS)} (or give a task file)")
    return TaskSpec(
        name=spec.env_id, obs_dim=spec.obs_dim, n_actions=spec.n_actions, n_qubits=spec.n_qubits,
        n_layers=spec.n_layers, observables=spec.observables, encoding="linear",
        input_scale=(1.0,) * spec.obs_dim, max_episode_steps=spec.max_episode_steps,
        solved_return=float(spec.solved_return),
    )


def resolve_task(task: TaskSpec | dict | str | None = None, env_id: str | None = None, obs_dim: int | None = None,
                 n_actions: int | None = None, metadata: dict[str, Any] | None = None,
                 source: str = "task") -> TaskSpec:
    """The task from the first of: ``task`` (a spec, a mapping, or a task file path), ``env_id``
    (a preset), ``obs_dim`` and ``n_actions`` (derived), the bag ``metadata`` ("task", a preset
    env_id, or obs_dim and n_actions); ``TaskError`` saying what to pass when none applies.
    """
    if isinstance(task, TaskSpec):
        return task
    if isinstance(task, dict):
        return TaskSpec.from_dict(task, source)
    if isinstance(task, (str, os.PathLike)) and str(task):
        return TaskSpec.from_yaml(task)
    if env_id:
        return preset(env_id)
    if (obs_dim is None) != (n_actions is None):
        raise TaskError("give both obs_dim and n_actions (or a task file)")
    if obs_dim is not None and n_actions is not None:
        return task_for(obs_dim, n_actions)
    metadata = metadata or {}
    if metadata.get("task") is not None:
        return TaskSpec.from_dict(metadata["task"], f"{source} metadata task")
    if isinstance(metadata.get("env_id"), str) and metadata["env_id"] in ENVS:
        return preset(metadata["env_id"])
    if type(metadata.get("obs_dim")) is int and type(metadata.get("n_actions")) is int:  # e.g. a Minari dataset's
        return task_for(metadata["obs_dim"], metadata["n_actions"])
    raise TaskError(f"{source}: the data names no task; give a task file, or obs_dim and n_actions")
