"""A YAML mapping from a robot's topics to the observation vector and from actions to commands.

Example (the simulated CartPole robot of the gym bridge's robot mode)::

    observation:
      inputs:
        - topic: joint_states               # relative names match /joint_states or /<ns>/joint_states
          type: sensor_msgs/msg/JointState
          fields: [position.cart, velocity.cart, position.pole, velocity.pole]
      sync: {slop: 0.02, queue_size: 10}    # only used with more than one input
      max_age: 0.1                          # seconds; an older observation gets the safe command
    command:
      topic: cmd
      type: std_msgs/msg/Float64
      actions:                              # action index -> message fields
        - {data: -1.0}                      # 0: push left
        - {data: 1.0}                       # 1: push right
      tolerance: 0.5
      safe: {data: 0.0}
    reward: "1.0"
    done: "abs(nx2) > 0.2095 or abs(nx0) > 2.4"
    episode: {topic: episode, type: std_msgs/msg/UInt32}

A driver that reports reward and episode ends itself, applies a force in newtons under
zero-order hold, echoes what it applied, and resets without publishing the state it failed in::

    observation:
      inputs:
        - {topic: /rig/state, type: sensor_msgs/msg/JointState,
           fields: [position.trolley, velocity.trolley, position.swing, velocity.swing]}
      period: 0.005                         # 200 Hz (else estimated from the log)
    command:
      topic: /rig/force
      type: std_msgs/msg/Float64
      actions: [{data: -10.0}, {data: 10.0}]
      applied: {topic: /rig/applied, type: std_msgs/msg/Float64}   # or field effort.<joint> of the state
    reward: {topic: /rig/score, type: std_msgs/msg/Float32}
    episode: {topic: /rig/finished, type: std_msgs/msg/Bool, final_state: omitted, max_steps: 200}

Keys
----
``observation.inputs`` (required, >= 1): each has ``topic``, ``type`` (``pkg/msg/Name`` or
``pkg/Name``, a type of the ROS 2 Jazzy message set) and ``fields`` (>= 1), concatenated in
order into the observation ``x0, x1, ...``. A field is

- a dotted attribute path to a number: ``pose.pose.position.x`` (``nav_msgs/msg/Odometry``),
  ``angular_velocity.z`` (``sensor_msgs/msg/Imu``), ``twist.linear.x`` (``TwistStamped``),
  ``data`` (``std_msgs/msg/Float64``);
- an element of a numeric array or sequence: ``data[3]`` (``Float32MultiArray``/
  ``Float64MultiArray``), ``orientation_covariance[0]``;
- for ``sensor_msgs/msg/JointState``: ``position.<joint>``, ``velocity.<joint>`` or
  ``effort.<joint>``, looked up by joint name in each message;
- or a one-key mapping ``{NAME: FIELD}`` that also names the value, so expressions may say
  ``NAME`` (and ``next_NAME`` for the next observation) besides ``x<i>``/``nx<i>``.

``observation.sync``: ``slop`` (seconds, > 0, default 0.05) and ``queue_size`` (default 10) of
the approximate-time synchroniser (see :mod:`cq2l_ros.robot.sync`). Stamps are the messages'
header stamps when every input type has a header, else their arrival (bag) times (a zero,
i.e. unset, header stamp counts as none).
``observation.max_age``: seconds, or absent (no age check).

``command`` (required): ``topic``, ``type``, ``actions`` (>= 1 entries, action index = position;
each maps dotted field paths to values: a number for a numeric field, a list of numbers for a
numeric array/sequence such as ``Float64MultiArray.data``, a string for a string field; a field
left out keeps its default, zero), ``tolerance`` (an executed command maps to the nearest action
by Euclidean distance over the numeric fields the table names; beyond ``tolerance`` it maps to
none; default: half the smallest distance between two actions), ``safe`` (fields of the command
sent when the policy may not act; default ``{}``, the all-zero message).

``observation.period``: the robot's control period in seconds (one tick); absent: estimated
from the log (the median spacing of the observations' times).

``command.applied`` (optional): where the robot reports the command it really applied, preferred
to pairing the command topic whenever it is mapped: ``{topic, type, field, scale}``, ``field``
a number of that type (``effort.<joint>`` of the ``JointState`` input itself, or ``data`` of an
echo topic such as ``std_msgs/msg/Float64``), ``scale`` (default 1) the applied value per unit of
the command (``field / scale`` is matched to the action table, which must then set exactly one
numeric field). ``command.hold_timeout`` (optional, seconds): a driver that stops holding a
command that old (a command timeout) applies its safe command instead; absent: held until the
next one (zero-order hold).

``reward`` (required) is an expression over ``x<i>``, ``nx<i>`` and the field names
(:mod:`cq2l_ros.robot.expressions`), or a topic the robot reports it on: ``{topic, type,
field}`` (``field`` default ``data``, a number: ``std_msgs/msg/Float32``, ``Float64``, ...).
``done`` (optional; absent: no terminal states from expressions) is an expression.
``episode`` (optional): a topic marking episode boundaries, ``topic``, ``type``, ``field``
(default ``data``) and ``kind``:

- ``counter`` (default for an integer field, e.g. ``std_msgs/msg/UInt32``): a change of value
  means a new episode began;
- ``end`` (default for a ``bool`` field, e.g. ``std_msgs/msg/Bool`` published every step): a
  true value marks the step it is published with as the episode's last step; a false value
  marks nothing (a change of value is no boundary);
- ``reset`` (default for a type without the field, e.g. ``std_msgs/msg/Empty``): every message
  means the robot reset; the next observation is a new episode's first.

``final_state`` (``published``, the default, or ``omitted``): whether the robot publishes the
state its last step ends in before it resets (some drivers publish the next episode's first
state instead). An episode's end is a truncation when its steps reach ``max_steps`` or its
duration reaches ``time_limit`` seconds (either optional), else terminal for an ``end`` flag or
a true ``done``; an episode that ends only by a ``counter`` or ``reset`` boundary is truncated
unless ``done`` says terminal. :mod:`cq2l_ros.robot.transitions` says which step each message
marks.

Every problem is a :class:`MappingError` whose one-line message names the key, e.g.
``observation.inputs[0].fields[1]: unknown field 'positon' of sensor_msgs/msg/JointState``.
A message that lacks a mapped joint (or array element) raises :class:`SkipMessage` from
:meth:`RobotMapping.observation`; callers count it and carry on.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.robot.expressions import Expression, ExpressionError

NUMERIC = {
    "bool", "byte", "char", "octet", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "float32", "float64",
}
STRING = {"string", "wstring"}
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_ARRAYS = ("position", "velocity", "effort")
_DTYPES = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8, "float32": np.float32,
           "float64": np.float64, **{f"{s}int{b}": np.dtype(f"{s}int{b}").type for s in ("", "u") for b in (8, 16, 32, 64)}}
_INDEXED = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\[(\d+)\]$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RESERVED = re.compile(r"^n?x\d+$")

TOP_KEYS = ("observation", "command", "reward", "done", "episode")


class MappingError(ValueError):
    """A mapping that cannot be used; the one-line message names the offending key."""


class SkipMessage(ValueError):
    """A message on a mapped topic that lacks a mapped value (e.g. a joint); count it and skip it."""

    def __init__(self, reason: str, key: tuple[str, str] | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        #: (topic, field) that was missing, for per-field counts.
        self.key = key


@lru_cache(maxsize=1)
def jazzy_typestore() -> Any:
    """The rosbags typestore of the ROS 2 Jazzy message definitions (built once)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def normalise_type(name: Any, key: str, typestore: Any = None) -> str:
    """``pkg/msg/Name`` for ``pkg/msg/Name`` or ``pkg/Name``; ``MappingError`` if unknown."""
    typestore = typestore or jazzy_typestore()
    if not isinstance(name, str) or not name:
        raise MappingError(f"{key}: must be a message type name such as std_msgs/msg/Float64, got {name!r}")
    parts = name.strip("/").split("/")
    full = f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else "/".join(parts)
    if full not in typestore.fielddefs:
        raise MappingError(f"{key}: unknown message type {name!r} (not in the ROS 2 Jazzy message set)")
    return full


def _fields_of(type_name: str, typestore: Any) -> list[tuple[str, tuple]]:
    return typestore.fielddefs[type_name][1]


def _describe(node: tuple) -> str:
    kind = int(node[0])
    if kind == 1:
        return node[1][0]
    if kind == 2:
        return f"a {node[1]} message"
    inner = _describe(node[1][0])
    return f"an array of {inner}" if kind == 3 else f"a sequence of {inner}"


@dataclass(frozen=True)
class FieldPath:
    """A resolved path to one value of a message type."""

    text: str
    steps: tuple[tuple[str, Any], ...]  # ("attr", name) | ("index", i) | ("joint", (array, joint))
    base: str  # leaf base type ('float64', 'string', ...), or '' for a whole numeric array/sequence
    length: int | None = None  # fixed length of a whole numeric array (None: a sequence)


def resolve_field(type_name: str, text: Any, key: str, typestore: Any = None, joints: bool = True) -> FieldPath:
    """Resolve ``text`` (see the module docstring) in ``type_name``; ``MappingError`` naming ``key``.

    The leaf may be a number or a string; a whole numeric array is resolved too (``base == ''``),
    callers decide what they accept.
    """
    typestore = typestore or jazzy_typestore()
    if not isinstance(text, str) or not text:
        raise MappingError(f"{key}: a field must be a dotted path string, got {text!r}")
    if joints and type_name == JOINT_STATE:
        head, _, joint = text.partition(".")
        if head in JOINT_ARRAYS:
            if not joint:
                raise MappingError(f"{key}: {text!r} needs a joint name: {head}.<joint>")
            return FieldPath(text, (("joint", (head, joint)),), "float64")
    current, steps = type_name, []
    parts = text.split(".")
    node: tuple = (2, type_name)
    for depth, part in enumerate(parts):
        match = _INDEXED.match(part)
        name, index = (match.group(1), int(match.group(2))) if match else (part, None)
        if int(node[0]) != 2:
            done = ".".join(parts[:depth])
            raise MappingError(f"{key}: {done!r} of {type_name} is {_describe(node)}, it has no field {part!r}")
        current = node[1]
        known = dict(_fields_of(current, typestore))
        if name not in known:
            where = f" of {current}" + (f" (in {type_name})" if current != type_name else "")
            raise MappingError(f"{key}: unknown field {name!r}{where} (fields: {', '.join(known) or 'none'})")
        node = known[name]
        steps.append(("attr", name))
        if index is not None:
            if int(node[0]) not in (3, 4):
                raise MappingError(f"{key}: {name!r} of {current} is {_describe(node)}, not an array; drop [{index}]")
            if int(node[0]) == 3 and index >= node[1][1]:
                raise MappingError(f"{key}: index {index} out of range: {name!r} of {current} has {node[1][1]} elements")
            steps.append(("index", index))
            node = node[1][0]
    kind = int(node[0])
    if kind == 1:
        return FieldPath(text, tuple(steps), node[1][0])
    if kind in (3, 4) and int(node[1][0][0]) == 1 and node[1][0][1][0] in NUMERIC:
        return FieldPath(text, tuple(steps), "", node[1][1] if kind == 3 else None)
    if kind == 2:
        names = ", ".join(n for n, _ in _fields_of(node[1], typestore))
        raise MappingError(f"{key}: type mismatch: {text!r} of {type_name} is {_describe(node)}, not a number "
                           f"(name one of its fields: {names})")
    raise MappingError(f"{key}: type mismatch: {text!r} of {type_name} is {_describe(node)}, not a number")


def _get(msg: Any, path: FieldPath, topic: str) -> Any:
    value = msg
    for kind, arg in path.steps:
        if kind == "attr":
            value = getattr(value, arg)
        elif kind == "index":
            if arg >= len(value):
                raise SkipMessage(f"{topic}: {path.text}: the message has {len(value)} elements", (topic, path.text))
            value = value[arg]
        else:  # joint
            array, joint = arg
            names = list(value.name)
            if joint not in names:
                raise SkipMessage(f"{topic}: no joint {joint!r} in the message (joints: {', '.join(names) or 'none'})",
                                  (topic, path.text))
            values = getattr(value, array)
            i = names.index(joint)
            if i >= len(values):
                raise SkipMessage(f"{topic}: the message has no {array} for joint {joint!r}", (topic, path.text))
            value = values[i]
    return value


@dataclass(frozen=True)
class ObservationInput:
    """One observation topic: its type and the fields taken from each message."""

    topic: str
    type_name: str
    fields: tuple[FieldPath, ...]
    has_header: bool

    def values(self, msg: Any) -> np.ndarray:
        """The part of the observation from ``msg`` (float64); ``SkipMessage`` if a value is missing."""
        out = np.empty(len(self.fields))
        for i, path in enumerate(self.fields):
            out[i] = float(_get(msg, path, self.topic))
        return out


@dataclass(frozen=True)
class SyncSettings:
    """Approximate-time synchronisation of several observation inputs."""

    slop: float = 0.05
    queue_size: int = 10


@dataclass(frozen=True)
class TopicSpec:
    """A topic and its message type."""

    topic: str
    type_name: str


@dataclass(frozen=True)
class TopicField:
    """One number taken from each message of a topic (a reward, an applied command)."""

    topic: str
    type_name: str
    field: FieldPath
    scale: float = 1.0

    def value(self, msg: Any) -> float:
        """The field of ``msg`` divided by ``scale``; ``SkipMessage`` if the message lacks it."""
        return float(_get(msg, self.field, self.topic)) / self.scale


EPISODE_KINDS = ("counter", "end", "reset")
FINAL_STATES = ("published", "omitted")


@dataclass(frozen=True)
class EpisodeSpec:
    """Episode boundaries from a topic (see the module docstring)."""

    topic: str
    type_name: str
    kind: str  # one of EPISODE_KINDS
    field: FieldPath | None  # None for kind "reset" on a type without the field
    final_state: str = "published"
    max_steps: int | None = None
    time_limit: float | None = None


def _number(value: Any, key: str, positive: bool = False, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MappingError(f"{key}: must be a finite number, got {value!r}")
    if integer and value != int(value):
        raise MappingError(f"{key}: must be an integer, got {value!r}")
    if positive and value <= 0:
        raise MappingError(f"{key}: must be > 0, got {value!r}")
    return value


def _section(obj: Any, key: str, allowed: Sequence[str], required: Sequence[str] = ()) -> dict[str, Any]:
    if not isinstance(obj, Mapping):
        raise MappingError(f"{key}: must be a mapping, got {type(obj).__name__}")
    for name in obj:
        if name not in allowed:
            raise MappingError(f"{key + '.' if key else ''}{name}: unknown key (allowed: {', '.join(allowed)})")
    for name in required:
        if name not in obj:
            raise MappingError(f"{key + '.' if key else ''}{name}: missing key")
    return dict(obj)


def _topic(value: Any, key: str) -> str:
    if not isinstance(value, str) or not value.strip("/") or " " in value:
        raise MappingError(f"{key}: must be a topic name, got {value!r}")
    return value


def topic_field(obj: Any, key: str, typestore: Any, scale: bool = False) -> TopicField:
    """A ``{topic, type, field[, scale]}`` section (``field`` default ``data``): one number per message."""
    allowed = ("topic", "type", "field", "scale") if scale else ("topic", "type", "field")
    spec = _section(obj, key, allowed, ("topic", "type"))
    type_name = normalise_type(spec["type"], f"{key}.type", typestore)
    path = resolve_field(type_name, spec.get("field", "data"), f"{key}.field", typestore)
    if path.base not in NUMERIC:
        raise MappingError(f"{key}.field: type mismatch: {path.text!r} of {type_name} is not a number")
    factor = float(_number(spec.get("scale", 1.0), f"{key}.scale"))
    if factor == 0:
        raise MappingError(f"{key}.scale: must not be 0")
    return TopicField(_topic(spec["topic"], f"{key}.topic"), type_name, path, factor)


def episode_spec(obj: Any, typestore: Any) -> EpisodeSpec:
    """The ``episode`` section (see the module docstring)."""
    spec = _section(obj, "episode", ("topic", "type", "field", "kind", "final_state", "max_steps", "time_limit"),
                    ("topic", "type"))
    type_name = normalise_type(spec["type"], "episode.type", typestore)
    names = dict(_fields_of(type_name, typestore))
    path: FieldPath | None = None
    if "field" in spec or "data" in names:
        key = "episode.field" if "field" in spec else "episode.type"
        path = resolve_field(type_name, spec.get("field", "data"), key, typestore)
        if path.base not in NUMERIC:
            raise MappingError(f"{key}: type mismatch: the {path.text} of {type_name} must be a number or "
                               "a bool (e.g. std_msgs/msg/UInt32, std_msgs/msg/Bool)")
    default = "reset" if path is None else "end" if path.base == "bool" else "counter"
    kind = spec.get("kind", default)
    if kind not in EPISODE_KINDS:
        raise MappingError(f"episode.kind: must be one of {', '.join(EPISODE_KINDS)}, got {kind!r}")
    if kind != "reset" and path is None:
        raise MappingError(f"episode.kind: {kind!r} needs a field; {type_name} has none (use kind: reset)")
    final_state = spec.get("final_state", "published")
    if final_state not in FINAL_STATES:
        raise MappingError(f"episode.final_state: must be one of {', '.join(FINAL_STATES)}, got {final_state!r}")
    max_steps = spec.get("max_steps")
    if max_steps is not None:
        max_steps = int(_number(max_steps, "episode.max_steps", positive=True, integer=True))
    time_limit = spec.get("time_limit")
    if time_limit is not None:
        time_limit = float(_number(time_limit, "episode.time_limit", positive=True))
    return EpisodeSpec(_topic(spec["topic"], "episode.topic"), type_name, kind, path, final_state, max_steps,
                       time_limit)


class CommandTable:
    """Action index -> command message fields, nearest-action matching and the safe command."""

    def __init__(self, obj: Any, typestore: Any) -> None:
        spec = _section(obj, "command", ("topic", "type", "actions", "tolerance", "safe", "applied", "hold_timeout"),
                        ("topic", "type", "actions"))
        self.topic = _topic(spec["topic"], "command.topic")
        self.type_name = normalise_type(spec["type"], "command.type", typestore)
        actions = spec["actions"]
        if not isinstance(actions, list) or not actions:
            raise MappingError(f"command.actions: must be a non-empty list of field mappings, got {actions!r}")
        self._paths: dict[str, FieldPath] = {}
        self.actions = [self._check_fields(a, f"command.actions[{i}]", typestore) for i, a in enumerate(actions)]
        self.safe = self._check_fields(spec.get("safe", {}), "command.safe", typestore)
        # The matching space: every numeric field any action sets (unset ones are zero).
        self.match_fields = sorted({k for a in self.actions for k in a if self._paths[k].base not in STRING})
        self._vectors = [self._vector_of(a) for a in self.actions]
        lengths = {v.shape[0] for v in self._vectors}
        if len(lengths) > 1:
            raise MappingError("command.actions: entries give arrays of different lengths; give every entry the same")
        if "tolerance" in spec:
            self.tolerance = float(_number(spec["tolerance"], "command.tolerance"))
            if self.tolerance < 0:
                raise MappingError(f"command.tolerance: must be >= 0, got {self.tolerance!r}")
        else:
            gaps = [np.linalg.norm(a - b) for i, a in enumerate(self._vectors) for b in self._vectors[i + 1 :]]
            self.tolerance = float(min(gaps) / 2) if gaps else math.inf
        for i, a in enumerate(self._vectors):
            for j in range(i):
                if np.array_equal(a, self._vectors[j]):
                    raise MappingError(f"command.actions[{i}]: the same command as command.actions[{j}]")
        hold = spec.get("hold_timeout")
        self.hold_timeout = None if hold is None else float(_number(hold, "command.hold_timeout", positive=True))
        self.applied: TopicField | None = None
        if spec.get("applied") is not None:
            if self._vectors[0].shape != (1,):
                raise MappingError("command.applied: needs an action table that sets exactly one numeric field "
                                   f"(it sets {', '.join(self.match_fields) or 'none'})")
            self.applied = topic_field(spec["applied"], "command.applied", typestore, scale=True)

    def nearest_value(self, value: float) -> int | None:
        """Index of the action nearest to a one-number command ``value`` (an applied command), or None."""
        if not math.isfinite(value):
            return None
        distances = [abs(value - float(v[0])) for v in self._vectors]
        best = int(np.argmin(distances))
        return best if distances[best] <= self.tolerance else None

    def _check_fields(self, obj: Any, key: str, typestore: Any) -> dict[str, Any]:
        if not isinstance(obj, Mapping):
            raise MappingError(f"{key}: must be a mapping of field paths to values, got {obj!r}")
        out: dict[str, Any] = {}
        for name, value in obj.items():
            where = f"{key}.{name}"
            path = resolve_field(self.type_name, name, where, typestore, joints=False)
            if any(kind == "index" for kind, _ in path.steps):
                raise MappingError(f"{where}: set a whole array (a list), not one element")
            if path.base in STRING:
                if not isinstance(value, str):
                    raise MappingError(f"{where}: type mismatch: {name!r} is a string, got {value!r}")
            elif path.base == "":
                if not isinstance(value, list) or not value:
                    raise MappingError(f"{where}: type mismatch: {name!r} is an array of numbers, got {value!r}")
                value = [_number(v, where) for v in value]
                if path.length is not None and len(value) != path.length:
                    raise MappingError(f"{where}: {name!r} has {path.length} elements, got {len(value)}")
            else:
                value = _number(value, where)
                if path.base not in ("float32", "float64") and value != int(value):
                    raise MappingError(f"{where}: type mismatch: {name!r} is {path.base}, got {value!r}")
            self._paths[name] = path
            out[name] = value
        return out

    def _vector_of(self, fields: Mapping[str, Any]) -> np.ndarray:
        parts = []
        for name in self.match_fields:
            value = fields.get(name, 0.0)
            parts.append(np.atleast_1d(np.asarray(value, dtype=np.float64)))
        return np.concatenate(parts) if parts else np.zeros(0)

    def nearest_action(self, msg: Any) -> int | None:
        """Index of the action nearest to an executed command ``msg``, or None beyond the tolerance."""
        parts = []
        for name in self.match_fields:
            parts.append(np.atleast_1d(np.asarray(_get(msg, self._paths[name], self.topic), dtype=np.float64)))
        vector = np.concatenate(parts) if parts else np.zeros(0)
        if vector.shape != self._vectors[0].shape or not np.all(np.isfinite(vector)):
            return None
        distances = [float(np.linalg.norm(vector - v)) for v in self._vectors]
        best = int(np.argmin(distances))
        return best if distances[best] <= self.tolerance else None


class RobotMapping:
    """A validated mapping (see the module docstring); build with :meth:`from_yaml` or :meth:`from_dict`."""

    def __init__(self, obj: Any, typestore: Any = None) -> None:
        typestore = typestore or jazzy_typestore()
        spec = _section(obj, "", TOP_KEYS, ("observation", "command", "reward"))
        self.source: dict[str, Any] = dict(obj)
        observation = _section(spec["observation"], "observation", ("inputs", "sync", "max_age", "period"),
                               ("inputs",))
        inputs = observation["inputs"]
        if not isinstance(inputs, list) or not inputs:
            raise MappingError("observation.inputs: must be a non-empty list of topics")
        self.inputs: list[ObservationInput] = []
        self.names: list[str | None] = []
        for i, item in enumerate(inputs):
            self.inputs.append(self._input(item, f"observation.inputs[{i}]", typestore))
        topics = [x.topic for x in self.inputs]
        for i, topic in enumerate(topics):
            if topic in topics[:i]:
                raise MappingError(f"observation.inputs[{i}].topic: {topic!r} is mapped twice; list all its fields once")
        sync = _section(observation.get("sync", {}), "observation.sync", ("slop", "queue_size"))
        self.sync = SyncSettings(
            float(_number(sync.get("slop", SyncSettings.slop), "observation.sync.slop", positive=True)),
            int(_number(sync.get("queue_size", SyncSettings.queue_size), "observation.sync.queue_size",
                        positive=True, integer=True)),
        )
        max_age = observation.get("max_age")
        self.max_age = None if max_age is None else float(_number(max_age, "observation.max_age", positive=True))
        period = observation.get("period")
        self.period = None if period is None else float(_number(period, "observation.period", positive=True))
        self.command = CommandTable(spec["command"], typestore)
        if self.command.topic in topics:
            raise MappingError(f"command.topic: {self.command.topic!r} is an observation input too")
        names = self.expression_names()
        #: The reward as a topic's field (None: the expression ``reward``).
        self.reward_topic: TopicField | None = None
        self.reward: Expression | None = None
        try:
            if isinstance(spec["reward"], Mapping):
                self.reward_topic = topic_field(spec["reward"], "reward", typestore)
            else:
                self.reward = Expression.parse(spec["reward"], names, "reward")
            self.done = None if spec.get("done") is None else Expression.parse(spec["done"], names, "done")
        except ExpressionError as err:
            raise MappingError(str(err)) from None
        self.episode: EpisodeSpec | None = None
        if spec.get("episode") is not None:
            self.episode = episode_spec(spec["episode"], typestore)
        applied = self.command.applied
        if applied is not None:
            same = [x for x in self.inputs if x.topic == applied.topic]
            if same and same[0].type_name != applied.type_name:
                raise MappingError(f"command.applied.type: {applied.topic!r} is an observation input of type "
                                   f"{same[0].type_name}, not {applied.type_name}")
            if applied.topic == self.command.topic:
                raise MappingError(f"command.applied.topic: {applied.topic!r} is the command topic itself; name the "
                                   "topic the robot reports the applied command on")

    def _input(self, item: Any, key: str, typestore: Any) -> ObservationInput:
        spec = _section(item, key, ("topic", "type", "fields"), ("topic", "type", "fields"))
        topic = _topic(spec["topic"], f"{key}.topic")
        type_name = normalise_type(spec["type"], f"{key}.type", typestore)
        fields = spec["fields"]
        if not isinstance(fields, list) or not fields:
            raise MappingError(f"{key}.fields: must be a non-empty list of field paths")
        paths = []
        for j, entry in enumerate(fields):
            where = f"{key}.fields[{j}]"
            name = None
            if isinstance(entry, Mapping):
                if len(entry) != 1:
                    raise MappingError(f"{where}: a named field is one 'NAME: FIELD' pair, got {dict(entry)!r}")
                (name, entry), = entry.items()
                if not isinstance(name, str) or not _NAME.match(name) or _RESERVED.match(name) \
                        or name.startswith("next_") or name in ("pi", "e", "inf"):
                    raise MappingError(f"{where}: {name!r} cannot name a field (an identifier, not x<i>, nx<i>, "
                                       "next_..., pi, e or inf)")
                if name in self.names:
                    raise MappingError(f"{where}: the name {name!r} is used twice")
            path = resolve_field(type_name, entry, where, typestore)
            if path.base not in NUMERIC:
                what = "a string" if path.base in STRING else "an array; pick one element with [i]"
                raise MappingError(f"{where}: type mismatch: {entry!r} of {type_name} is {what}, not a number")
            paths.append(path)
            self.names.append(name)
        has_header = any(n == "header" for n, _ in _fields_of(type_name, typestore))
        return ObservationInput(topic, type_name, tuple(paths), has_header)

    @classmethod
    def from_dict(cls, obj: Any, typestore: Any = None) -> RobotMapping:
        """A mapping from parsed YAML/JSON; ``MappingError`` with a one-line message."""
        return cls(obj, typestore)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike, typestore: Any = None) -> RobotMapping:
        """A mapping from a YAML file; ``MappingError`` naming the file and the key."""
        import yaml

        path = Path(path)
        try:
            obj = yaml.safe_load(path.read_text())
        except OSError as err:
            raise MappingError(f"{path}: cannot read: {err.strerror or err}") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            raise MappingError(f"{path}: not valid YAML{where}") from None
        try:
            mapping = cls(obj, typestore)
        except MappingError as err:
            raise MappingError(f"{path}: {err}") from None
        mapping.path = str(path)
        return mapping

    path: str | None = None

    @property
    def obs_dim(self) -> int:
        """Length of the observation vector."""
        return len(self.names)

    @property
    def n_actions(self) -> int:
        """Number of actions (entries of the action table)."""
        return len(self.command.actions)

    @property
    def sync_on_headers(self) -> bool:
        """True if every input type has a header: synchronise on header stamps, else on arrival times."""
        return all(x.has_header for x in self.inputs)

    def expression_names(self) -> list[str]:
        """The names reward/done expressions may use."""
        names = [f"x{i}" for i in range(self.obs_dim)] + [f"nx{i}" for i in range(self.obs_dim)]
        for name in self.names:
            if name:
                names += [name, f"next_{name}"]
        return names

    def expression_env(self, obs: np.ndarray, next_obs: np.ndarray) -> dict[str, np.ndarray]:
        """Bindings of :meth:`expression_names` for observation rows ``obs`` and ``next_obs`` ``(N, D)``."""
        env: dict[str, np.ndarray] = {}
        for i, name in enumerate(self.names):
            env[f"x{i}"], env[f"nx{i}"] = obs[:, i], next_obs[:, i]
            if name:
                env[name], env[f"next_{name}"] = obs[:, i], next_obs[:, i]
        return env

    def observation(self, messages: Mapping[str, Any]) -> np.ndarray:
        """The observation (float64, ``obs_dim``) from one message per input topic.

        ``SkipMessage`` if a mapped joint or element is absent; ``KeyError`` if a topic is missing.
        """
        return np.concatenate([x.values(messages[x.topic]) for x in self.inputs])

    def command_fields(self, index: int) -> dict[str, Any]:
        """The command fields of action ``index`` (``IndexError`` outside the table)."""
        if not 0 <= index < self.n_actions:
            raise IndexError(f"action {index} outside the table of {self.n_actions}")
        return dict(self.command.actions[index])

    def safe_fields(self) -> dict[str, Any]:
        """The fields of the safe command."""
        return dict(self.command.safe)

    def nearest_action(self, msg: Any) -> int | None:
        """The action an executed command ``msg`` stands for, or None beyond the tolerance."""
        return self.command.nearest_action(msg)

    def to_dict(self) -> dict[str, Any]:
        """The mapping as given (for provenance in bag and checkpoint metadata)."""
        return dict(self.source)


def fill_message(msg: Any, fields: Mapping[str, Any]) -> Any:
    """Set dotted ``fields`` on ``msg`` (rclpy messages and rosbags dataclasses alike); returns ``msg``.

    A value takes the type of the attribute it replaces (float, int, numpy or ``array.array``),
    so rclpy's type checks pass with values written as YAML numbers.
    """
    for name, value in fields.items():
        *parents, leaf = name.split(".")
        target = msg
        for part in parents:
            target = getattr(target, part)
        current = getattr(target, leaf)
        setattr(target, leaf, _like(current, value))
    return msg


def _like(current: Any, value: Any) -> Any:
    import array

    if isinstance(current, bool) or isinstance(current, np.bool_):
        return bool(value)
    if isinstance(current, float):
        return float(value)
    if isinstance(current, int):
        return int(value)
    if isinstance(current, np.ndarray):
        return np.asarray(value, dtype=current.dtype)
    if isinstance(current, array.array):
        return array.array(current.typecode, [float(v) if current.typecode in "fd" else int(v) for v in value])
    if isinstance(current, (list, tuple)):
        return list(value)
    return value


def stamp_ns(msg: Any) -> int | None:
    """The header stamp of ``msg`` in nanoseconds, or None if its type has no header."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def default_message(type_name: str, typestore: Any = None) -> Any:
    """A rosbags message of ``type_name`` with every field zero / empty."""
    typestore = typestore or jazzy_typestore()
    kwargs = {name: _default(node, typestore) for name, node in _fields_of(type_name, typestore)}
    return typestore.types[type_name](**kwargs)


def _default(node: tuple, typestore: Any) -> Any:
    kind = int(node[0])
    if kind == 1:
        base = node[1][0]
        return "" if base in STRING else False if base == "bool" else 0.0 if base.startswith("float") else 0
    if kind == 2:
        return default_message(node[1], typestore)
    inner = node[1][0]
    numeric = int(inner[0]) == 1 and inner[1][0] in NUMERIC
    count = node[1][1] if kind == 3 else 0
    if numeric:
        return np.zeros(count, dtype=_DTYPES[inner[1][0]])
    return [_default(inner, typestore) for _ in range(count)]


def new_message(type_name: str, fields: Mapping[str, Any] | None = None, typestore: Any = None) -> Any:
    """A rosbags message of ``type_name`` with ``fields`` set (others zero)."""
    return fill_message(default_message(type_name, typestore), fields or {})

