"""rosbag2 files of transitions, through the pure-Python ``rosbags`` library.

Bags hold ``std_msgs/msg/Float32MultiArray`` messages on ``/cq2l/transitions`` (CDR, MCAP by
default, sqlite3 on request), exactly what the trainer node subscribes to, so ``ros2 bag
play`` of such a bag feeds it. A bag is a directory with ``metadata.yaml`` (rosbag2 v9);
a single ``.mcap`` / ``.db3`` file without metadata is read too.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cq2l_ros.data.codec import (
    CodecError,
    check_layout,
    check_rows,
    infer_obs_dim,
    parse_float32_multiarray_cdr,
    serialize_float32_multiarray_cdr,
)
from cq2l_ros.data.dataset import Transitions, row_width
from cq2l_ros.fileio import InputFileError, require_regular_file

TOPIC = "/cq2l/transitions"
MSGTYPE = "std_msgs/msg/Float32MultiArray"
STORAGES = ("mcap", "sqlite3")
#: custom_data key under which the package stores its JSON metadata (env id, seeds, ...).
METADATA_KEY = "cq2l_ros"


class BagError(ValueError):
    """A bag that cannot be used; the message names the file and the problem."""


@dataclass
class BagContents:
    """Transitions of one bag plus what the bag says about itself."""

    transitions: Transitions
    metadata: dict[str, Any] = field(default_factory=dict)
    messages: int = 0
    storage: str = ""


def reliable_qos(depth: int = 1000):
    """The QoS recorded for the transitions topic: reliable, volatile, keep-last ``depth``."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(0x7FFFFFFF, 0xFFFFFFFF)
    return Qos(
        QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE, QosDurability.VOLATILE,
        never, never, QosLiveliness.AUTOMATIC, never, False,
    )


class StagedBagWriter:
    """A new rosbag2 bag (v9), written under a temporary name and renamed into place on a clean
    close, so an interrupted write never leaves a bag that looks complete (a context manager).

    ``metadata`` goes into ``custom_data`` under :data:`METADATA_KEY`. Connections are added
    with the Jazzy typestore, so each carries its message definition and RIHS01 type hash.
    A message without an explicit time is stamped with ``clock()`` (nanoseconds; wall-clock
    ``time.time_ns`` unless a test passes a deterministic one), and every stamp is made strictly
    later than the one before, so the bag's times are monotone whatever the clock does.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        storage: str = "mcap",
        metadata: dict[str, Any] | None = None,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in STORAGES:
            raise BagError(f"{path}: storage must be one of {STORAGES}, got {storage!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: exists already, not overwriting")
        # rosbags names the storage file after the bag folder, so the partial bag is a
        # folder of the final name inside a hidden staging folder.
        self._staging = self.path.with_name(f".{self.path.name}.partial")
        if self._staging.exists():
            shutil.rmtree(self._staging)
        self._staging.mkdir(parents=True)
        self._tmp = self._staging / self.path.name
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self._tmp, version=9, storage_plugin=plugin)
        self._writer.set_custom_data(METADATA_KEY, json.dumps(metadata or {}, sort_keys=True))
        self._writer.open()
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._clock = clock
        self._time_ns = -1
        self.messages = 0

    def add_connection(self, topic: str, msgtype: str, qos: Any = None) -> Any:
        """A rosbags connection for ``topic`` of ``msgtype`` (QoS default: reliable, depth 1000)."""
        return self._writer.add_connection(
            topic, msgtype, typestore=self.typestore, offered_qos_profiles=[qos or reliable_qos()]
        )

    def _stamp(self, timestamp_ns: int | None) -> int:
        """``timestamp_ns`` (or the clock's time), moved past the previous message's stamp."""
        wanted = int(timestamp_ns) if timestamp_ns is not None else int(self._clock())
        self._time_ns = max(wanted, self._time_ns + 1)
        return self._time_ns

    def close(self) -> Path:
        """Finish the bag and move it into place."""
        self._writer.close()
        os.replace(self._tmp, self.path)
        self._staging.rmdir()
        return self.path

    def abort(self) -> None:
        """Drop the partial bag."""
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - the bag is being thrown away
            pass
        shutil.rmtree(self._staging, ignore_errors=True)

    def __enter__(self: _Writer) -> _Writer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


_Writer = TypeVar("_Writer", bound=StagedBagWriter)


class BagWriter(StagedBagWriter):
    """Streams transition messages into a new bag (see :class:`StagedBagWriter`)."""

    def __init__(
        self,
        path: str | os.PathLike,
        storage: str = "mcap",
        metadata: dict[str, Any] | None = None,
        qos: Any = None,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(path, storage, metadata, clock)
        self._conn = self.add_connection(TOPIC, MSGTYPE, qos)
        self.rows = 0

    def write_rows(self, rows: np.ndarray, timestamp_ns: int | None = None) -> None:
        """One message holding ``rows`` (N >= 1), stamped ``timestamp_ns`` (default: now)."""
        rows = np.atleast_2d(rows)
        self._stamp(timestamp_ns)
        self._writer.write(self._conn, self._time_ns, serialize_float32_multiarray_cdr(rows))
        self.messages += 1
        self.rows += rows.shape[0]

    def write_raw(self, cdr: bytes, n_rows: int, timestamp_ns: int) -> None:
        """One already-serialised (and validated) message of ``n_rows`` transitions."""
        self._stamp(timestamp_ns)
        self._writer.write(self._conn, self._time_ns, cdr)
        self.messages += 1
        self.rows += n_rows

    def write(
        self,
        transitions: Transitions,
        rows_per_message: int = 1,
        timestamps_ns: np.ndarray | None = None,
    ) -> None:
        """All ``transitions``, ``rows_per_message`` per message. With ``timestamps_ns`` (one
        per transition: when it happened) a message is stamped with the time of its last row,
        else with the clock's time as it is written.
        """
        rows = transitions.to_rows()
        if timestamps_ns is not None and len(timestamps_ns) != rows.shape[0]:
            raise BagError(f"{self.path}: {len(timestamps_ns)} timestamps for {rows.shape[0]} transitions")
        for start in range(0, rows.shape[0], rows_per_message):
            stop = min(start + rows_per_message, rows.shape[0])
            self.write_rows(rows[start:stop], None if timestamps_ns is None else int(timestamps_ns[stop - 1]))


def write_bag(
    path: str | os.PathLike,
    transitions: Transitions,
    storage: str = "mcap",
    metadata: dict[str, Any] | None = None,
    rows_per_message: int = 1,
    timestamps_ns: np.ndarray | None = None,
    clock: Callable[[], int] = time.time_ns,
) -> Path:
    """Write ``transitions`` as a new bag; returns its path. Messages are stamped with
    ``timestamps_ns`` (one per transition, see ``BagWriter.write``) or by ``clock``.
    """
    with BagWriter(path, storage, metadata, clock=clock) as writer:
        writer.write(transitions, rows_per_message, timestamps_ns)
    return Path(path)


def _open_storage(path: Path):
    """(reader, storage name, custom metadata) for a bag directory or a single storage file."""
    from rosbags.rosbag2 import Reader

    if not path.is_dir() and path.suffix not in (".mcap", ".db3"):
        raise BagError(f"{path}: not a rosbag2 directory, .mcap or .db3 file")
    opened = [path] if not path.is_dir() else [f for f in path.iterdir() if f.name == "metadata.yaml"
                                               or f.suffix in (".mcap", ".db3")]
    try:  # the files the reader opens: a FIFO would block it, a device never end
        for file in opened:
            require_regular_file(file, "a bag's file")
    except InputFileError as err:
        raise BagError(str(err)) from None
    reader = Reader(path)
    reader.open()
    custom = reader.storage.metadata.custom or {}
    files = [path] if not path.is_dir() else list(path.iterdir())
    storage = "mcap" if any(f.suffix == ".mcap" for f in files) else "sqlite3"
    return reader, storage, custom


def iter_bag_messages(path: str | os.PathLike) -> Iterator[tuple[int, bytes]]:
    """``(timestamp_ns, cdr bytes)`` of each transitions message, in order, one at a time
    (nothing is validated: ``scan_bag`` first); ``BagError`` if the file cannot be read.
    """
    path = Path(path)
    (reader, conns), _, _ = _open_checked(path)
    count = 0
    try:
        for _, timestamp, raw in reader.messages(conns):
            count += 1
            yield timestamp, raw
    except Exception as err:  # rosbags raises several error types for damaged files
        raise BagError(f"{path}: unreadable after {count} messages (truncated or corrupt?): {err}") from None
    finally:
        reader.close()


def _open_checked(path: Path):
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader, storage, custom = _open_storage(path)
    except BagError:
        raise
    except Exception as err:  # rosbags raises several error types for damaged files
        raise BagError(f"{path}: cannot open as a rosbag2 bag (truncated or corrupt?): {err}") from None
    conns = [c for c in reader.connections if c.topic == TOPIC]
    if not conns:
        topics = sorted({c.topic for c in reader.connections})
        reader.close()
        raise BagError(f"{path}: no topic {TOPIC} in the bag (topics: {topics or 'none'})")
    wrong = [c.msgtype for c in conns if c.msgtype != MSGTYPE]
    if wrong:
        reader.close()
        raise BagError(f"{path}: topic {TOPIC} has type {wrong[0]}, expected {MSGTYPE}")
    return (reader, conns), storage, custom


def parse_bag_metadata(custom: Any, path: str | os.PathLike = "bag") -> dict[str, Any]:
    """The package's metadata from a bag's ``custom_data`` (``{}`` if it has none).

    ``BagError`` if the entry is there but is not a JSON object, or if its ``obs_dim`` is
    not a non-negative integer (0: not recorded).
    """
    if custom is None:
        return {}
    if not isinstance(custom, Mapping):
        raise BagError(f"{path}: custom_data must be a mapping, got {type(custom).__name__}")
    if METADATA_KEY not in custom:
        return {}
    text = custom[METADATA_KEY]
    try:
        if not isinstance(text, str):
            raise TypeError(f"a {type(text).__name__}")
        metadata = json.loads(text)
        if not isinstance(metadata, dict):
            raise TypeError(f"a JSON {type(metadata).__name__}")
    except (TypeError, ValueError, RecursionError) as err:
        raise BagError(f"{path}: custom_data {METADATA_KEY} must be a JSON object, got {err}") from None
    obs_dim = metadata.get("obs_dim")
    if obs_dim is not None and (type(obs_dim) is not int or obs_dim < 0):
        raise BagError(f"{path}: metadata obs_dim must be a non-negative integer, got {obs_dim!r}")
    return metadata


@dataclass
class BagSummary:
    """What one validating pass over a bag found (none of its data is kept)."""

    metadata: dict[str, Any]
    storage: str
    obs_dim: int
    messages: int
    rows: int


#: Values checked at a time while a bag streams by (512 kB as float64 rows).
SCAN_BATCH_VALUES = 1 << 16


def scan_bag(
    path: str | os.PathLike,
    obs_dim: int | None = None,
    n_actions: int | None = None,
    on_rows: Callable[[np.ndarray], None] | None = None,
) -> BagSummary:
    """Validate every message of a bag in one streaming pass; ``BagError`` naming the file
    and the problem.

    ``on_rows`` receives the validated rows ``(n, 2D+4)`` (float64) batch by batch, in order;
    without it nothing but the summary outlives a batch. ``obs_dim`` (and ``n_actions``)
    check the data against an environment; without them the observation length is taken
    from the bag's metadata or the first message's width.
    """
    path = Path(path)
    (reader, conns), storage, custom = _open_checked(path)
    messages = rows = n_values = 0
    first = 1  # first message of the batch being collected
    chunks: list[bytes] = []
    little: bool | None = None

    def flush() -> None:
        nonlocal chunks, n_values, first, rows
        assert obs_dim is not None  # the first message set it
        values = np.frombuffer(b"".join(chunks), dtype="<f4" if little else ">f4")
        batch = values.astype(np.float64).reshape(-1, row_width(obs_dim))
        try:
            check_rows(batch, obs_dim, n_actions)
        except CodecError as err:
            raise BagError(f"{path}: messages {first}-{messages}: {err}") from None
        rows += batch.shape[0]
        if on_rows is not None:
            on_rows(batch)
        chunks, n_values, first = [], 0, messages + 1

    try:
        metadata = parse_bag_metadata(custom, path)
        if obs_dim is None and metadata.get("obs_dim"):
            obs_dim = metadata["obs_dim"]
        # Fast path: a message of the previous one's length with the same header (layout
        # bytes, value count included) needs no parse.
        header, header_len, length, count = b"", -1, -1, 0
        for _, _, raw in reader.messages(conns):
            messages += 1
            if len(raw) != length or raw[:header_len] != header:
                dims, offset, data = parse_float32_multiarray_cdr(raw)
                if obs_dim is None:
                    if len(dims) != 2:
                        raise CodecError("layout must have 2 dimensions (transition, field)")
                    obs_dim = infer_obs_dim(dims[1][1])
                check_layout(dims, offset, len(data), obs_dim)
                if little is not None and (raw[1] == 1) != little:
                    raise CodecError("messages mix big- and little-endian CDR")
                little, count, length = raw[1] == 1, len(data), len(raw)
                header_len = length - 4 * count  # the parser guarantees the data ends the message
                header = bytes(raw[:header_len])
            chunks.append(raw[header_len:])
            n_values += count
            if n_values >= SCAN_BATCH_VALUES:
                flush()
        if chunks:
            flush()
    except BagError:
        raise
    except CodecError as err:
        raise BagError(f"{path}: message {messages}: {err}") from None
    except Exception as err:  # truncated chunk, bad compression, ...
        raise BagError(f"{path}: unreadable after {messages} messages (truncated or corrupt?): {err}") from None
    finally:
        reader.close()
    if not messages or obs_dim is None:
        raise BagError(f"{path}: topic {TOPIC} holds no messages")
    return BagSummary(metadata, storage, obs_dim, messages, rows)


def read_bag(
    path: str | os.PathLike,
    obs_dim: int | None = None,
    n_actions: int | None = None,
) -> BagContents:
    """Load every transition of a bag (``scan_bag`` keeping the rows); ``BagError`` naming
    the file and the problem.
    """
    parts: list[np.ndarray] = []
    summary = scan_bag(path, obs_dim, n_actions, parts.append)
    rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return BagContents(Transitions.from_rows(rows, summary.obs_dim), summary.metadata, summary.messages,
                       summary.storage)


def read_bags(paths: list[str | os.PathLike], obs_dim: int | None = None, n_actions: int | None = None) -> BagContents:
    """All transitions of several bags, in the order given (metadata of the first); each bag's
    last episode ends with it (``Transitions.join_sources``).
    """
    if not paths:
        raise BagError("no bag given")
    parts = [read_bag(p, obs_dim, n_actions) for p in paths]
    dims = {p.transitions.obs_dim for p in parts}
    if len(dims) > 1:
        raise BagError(f"bags disagree on the observation length: {sorted(dims)}")
    return BagContents(
        Transitions.join_sources([p.transitions for p in parts]),
        parts[0].metadata,
        sum(p.messages for p in parts),
        parts[0].storage,
    )
