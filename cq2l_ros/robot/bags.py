"""Typed multi-topic rosbag2 bags (any topics, as ``ros2 bag record`` writes them), through rosbags.

:func:`read_messages` reads chosen topics of a bag (a directory with ``metadata.yaml``, or a
single ``.mcap`` / ``.db3`` file), deserialises each message with the ROS 2 Jazzy typestore and
yields ``(topic, stamp_ns, msg)`` in time order, ``stamp_ns`` being the bag's (receive) time.
:class:`TypedBagWriter` writes typed messages with full connection metadata (message definition
and RIHS01 type hash from the typestore, QoS), so ``ros2 bag info`` and rosbags agree on the
types; the package metadata goes into ``custom_data`` as in :mod:`cq2l_ros.data.bags`.

Topic names: an absolute name (``/robot/joint_states``) must match exactly; a relative one
(``joint_states``) matches ``/joint_states``, else the one bag topic ending in ``/joint_states``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from cq2l_ros.data.bags import BagError, StagedBagWriter, _open_storage, parse_bag_metadata, reliable_qos
from cq2l_ros.robot.mapping import jazzy_typestore


class BagMessage(NamedTuple):
    """One deserialised message of a bag."""

    topic: str
    stamp_ns: int
    msg: Any


@dataclass
class BagTopics:
    """What a bag holds: topic -> message type and count, the package metadata, the storage."""

    types: dict[str, str]
    counts: dict[str, int]
    metadata: dict[str, Any]
    storage: str


def _open(path: Path):
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        return _open_storage(path)
    except BagError:
        raise
    except Exception as err:  # rosbags raises several error types for damaged files
        raise BagError(f"{path}: cannot open as a rosbag2 bag (truncated or corrupt?): {err}") from None


def bag_topics(path: str | os.PathLike) -> BagTopics:
    """The topics of a bag with their types and message counts."""
    path = Path(path)
    reader, storage, custom = _open(path)
    try:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        return BagTopics(types, counts, parse_bag_metadata(custom, path), storage)
    finally:
        reader.close()


def resolve_topic(name: str, available: Mapping[str, str], path: str | os.PathLike = "bag") -> str:
    """The bag topic ``name`` refers to (see the module docstring); ``BagError`` if none or ambiguous."""
    if name.startswith("/"):
        if name in available:
            return name
    else:
        if f"/{name}" in available:
            return f"/{name}"
        ends = sorted(t for t in available if t.endswith(f"/{name}"))
        if len(ends) == 1:
            return ends[0]
        if len(ends) > 1:
            raise BagError(f"{path}: topic {name!r} is ambiguous: {', '.join(ends)}; give the absolute name")
    raise BagError(f"{path}: no topic {name!r} in the bag (topics: {', '.join(sorted(available)) or 'none'})")


def read_messages(
    path: str | os.PathLike,
    topics: Mapping[str, str | None] | None = None,
    typestore: Any = None,
) -> Iterator[BagMessage]:
    """Deserialised messages of ``topics`` (name -> expected type, or None for any), in time order.

    Messages carry the name asked for (a relative name stays relative). Without ``topics``
    every topic is read under its bag name. ``BagError`` for a missing topic, a topic of another
    type, a type outside the Jazzy message set, or a damaged file.
    """
    path = Path(path)
    typestore = typestore or jazzy_typestore()
    reader, _, _ = _open(path)
    count = 0
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        wanted = dict(topics) if topics is not None else dict.fromkeys(available)
        names: dict[str, str] = {}  # bag topic -> name asked for
        for name, expected in wanted.items():
            topic = resolve_topic(name, available, path)
            if expected is not None and available[topic] != expected:
                raise BagError(f"{path}: topic {topic} has type {available[topic]}, the mapping expects {expected}")
            if available[topic] not in typestore.fielddefs:
                raise BagError(f"{path}: topic {topic} has type {available[topic]}, not in the ROS 2 Jazzy message set")
            names[topic] = name
        conns = [c for c in reader.connections if c.topic in names]
        for conn, timestamp, raw in reader.messages(conns):
            count += 1
            try:
                msg = typestore.deserialize_cdr(raw, conn.msgtype)
            except Exception as err:  # noqa: BLE001 - any decoding failure is the bag's
                raise BagError(f"{path}: message {count} on {conn.topic} cannot be decoded as {conn.msgtype}: "
                               f"{type(err).__name__}: {err}") from None
            yield BagMessage(names[conn.topic], int(timestamp), msg)
    except BagError:
        raise
    except Exception as err:  # truncated chunk, bad compression, ...
        raise BagError(f"{path}: unreadable after {count} messages (truncated or corrupt?): {err}") from None
    finally:
        reader.close()


class TypedBagWriter(StagedBagWriter):
    """Writes typed (rosbags) messages on any topics into a new bag (a context manager).

    Staging, ``custom_data`` metadata, monotone stamps and the type hash of each connection are
    :class:`cq2l_ros.data.bags.StagedBagWriter`'s; this adds topics by name and serialises
    messages with the Jazzy typestore.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", metadata: dict[str, Any] | None = None,
                 clock: Callable[[], int] = time.time_ns) -> None:
        super().__init__(path, storage, metadata, clock)
        self._conns: dict[str, Any] = {}

    def add_topic(self, topic: str, type_name: str, qos: Any = None) -> None:
        """Declare ``topic`` (absolute or relative; stored absolute) of ``type_name`` (QoS default: reliable, depth 10)."""
        name = topic if topic.startswith("/") else f"/{topic}"
        if name in self._conns:
            raise BagError(f"{self.path}: topic {name} added twice")
        if type_name not in self.typestore.fielddefs:
            raise BagError(f"{self.path}: {type_name} is not in the ROS 2 Jazzy message set")
        self._conns[name] = self.add_connection(name, type_name, qos or reliable_qos(10))

    def write(self, topic: str, stamp_ns: int | None, msg: Any) -> int:
        """Serialise ``msg`` onto ``topic`` (added first) at ``stamp_ns`` (None: the clock); returns the stamp used."""
        return self.write_raw(topic, stamp_ns, self.typestore.serialize_cdr(msg, self._conn(topic).msgtype))

    def write_raw(self, topic: str, stamp_ns: int | None, cdr: bytes) -> int:
        """An already-serialised (CDR, e.g. from an rclpy ``raw=True`` subscription) message, as ``write``."""
        conn = self._conn(topic)
        stamp = self._stamp(stamp_ns)
        self._writer.write(conn, stamp, cdr)
        self.messages += 1
        return stamp

    def _conn(self, topic: str) -> Any:
        name = topic if topic.startswith("/") else f"/{topic}"
        conn = self._conns.get(name)
        if conn is None:
            raise BagError(f"{self.path}: topic {name} was not added")
        return conn
