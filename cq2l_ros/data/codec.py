"""The transition message contract, independent of rclpy and rosbags.

A ``std_msgs/msg/Float32MultiArray`` carries N >= 1 transitions as a 2-D array:
``layout.dim[0] = ("transition", N, N*W)``, ``layout.dim[1] = ("field", W, W)``,
``data_offset = 0``, rows ``[obs (D), action, reward, next_obs (D), terminated, truncated]``,
``W = 2D + 4``. ``decode_rows`` checks every part of that and raises ``CodecError``.
"""

from __future__ import annotations

import struct

import numpy as np

from cq2l_ros.data.dataset import Transitions, row_width

TRANSITION_LABEL = "transition"
FIELD_LABEL = "field"
#: Largest number of transitions accepted in one message.
MAX_ROWS_PER_MESSAGE = 1_000_000


class CodecError(ValueError):
    """A transitions message that does not follow the contract."""


class LayoutError(CodecError):
    """The bytes or the layout are wrong (as opposed to the values in a well-formed array)."""


def layout_dims(n_rows: int, width: int) -> list[tuple[str, int, int]]:
    """``(label, size, stride)`` of the two layout dimensions."""
    return [(TRANSITION_LABEL, n_rows, n_rows * width), (FIELD_LABEL, width, width)]


def check_layout(dims: list[tuple[str, int, int]], data_offset: int, n_values: int, obs_dim: int) -> int:
    """Check the layout of a message against the contract; returns the number of rows N."""
    width = row_width(obs_dim)
    if len(dims) != 2:
        raise LayoutError(f"layout must have 2 dimensions (transition, field), got {len(dims)}")
    (label0, n_rows, stride0), (label1, size1, stride1) = dims
    if label0 != TRANSITION_LABEL or label1 != FIELD_LABEL:
        raise LayoutError(
            f"layout labels must be ('{TRANSITION_LABEL}', '{FIELD_LABEL}'), got ({label0!r}, {label1!r})"
        )
    if size1 != width or stride1 != width:
        raise LayoutError(
            f"field dimension must have size and stride {width} (obs_dim {obs_dim}), got {size1}/{stride1}"
        )
    if not 1 <= n_rows <= MAX_ROWS_PER_MESSAGE:
        raise LayoutError(f"a message must carry 1..{MAX_ROWS_PER_MESSAGE} transitions, got {n_rows}")
    if stride0 != n_rows * width:
        raise LayoutError(f"transition stride must be {n_rows * width}, got {stride0}")
    if data_offset != 0:
        raise LayoutError(f"data_offset must be 0, got {data_offset}")
    if n_values != n_rows * width:
        raise LayoutError(f"layout says {n_rows}x{width} = {n_rows * width} values, data has {n_values}")
    return n_rows


def decode_rows(
    dims: list[tuple[str, int, int]],
    data_offset: int,
    data: np.ndarray,
    obs_dim: int,
    n_actions: int | None = None,
) -> np.ndarray:
    """Validated rows ``(N, 2D+4)`` (float64) of a message's layout and data."""
    n_rows = check_layout(dims, data_offset, len(data), obs_dim)
    rows = np.asarray(data, dtype=np.float64).reshape(n_rows, row_width(obs_dim))
    check_rows(rows, obs_dim, n_actions)
    return rows


def decode_message(raw: bytes, obs_dim: int | None, n_actions: int | None = None) -> np.ndarray:
    """Validated rows of one serialised transitions message (``obs_dim`` None: from its width)."""
    dims, offset, data = parse_float32_multiarray_cdr(raw)
    if obs_dim is None:
        if len(dims) != 2:
            raise LayoutError("layout must have 2 dimensions (transition, field)")
        obs_dim = infer_obs_dim(dims[1][1])
    return decode_rows(dims, offset, data, obs_dim, n_actions)


def check_rows(rows: np.ndarray, obs_dim: int, n_actions: int | None = None) -> None:
    """Raise ``CodecError`` unless the rows are finite with valid actions and flags."""
    d = obs_dim
    if rows.ndim != 2 or rows.shape[1] != row_width(d):
        raise CodecError(f"rows must have width {row_width(d)} for obs_dim {d}, got shape {rows.shape}")
    if not np.all(np.isfinite(rows)):
        raise CodecError("transition values must be finite (found NaN or Inf)")
    actions = rows[:, d]
    if np.any(actions != np.round(actions)) or np.any(actions < 0):
        raise CodecError("actions must be non-negative integers")
    if n_actions is not None and np.any(actions >= n_actions):
        raise CodecError(f"actions must be < {n_actions}, got {int(actions.max())}")
    flags = rows[:, 2 * d + 2 :]
    if np.any((flags != 0) & (flags != 1)):
        raise CodecError("terminated/truncated must be 0 or 1")


def decode_transitions(dims, data_offset, data, obs_dim, n_actions=None) -> Transitions:
    """``decode_rows`` as ``Transitions``."""
    return Transitions.from_rows(decode_rows(dims, data_offset, data, obs_dim, n_actions), obs_dim)


def infer_obs_dim(width: int) -> int:
    """D from a row width W = 2D + 4."""
    if width < 6 or (width - 4) % 2:
        raise LayoutError(f"row width {width} is not 2*obs_dim + 4")
    return (width - 4) // 2


# ---- CDR (what rosbag2 stores) for Float32MultiArray, parsed without a message library ----


def parse_float32_multiarray_cdr(raw: bytes | memoryview) -> tuple[list[tuple[str, int, int]], int, np.ndarray]:
    """``(dims, data_offset, data)`` of a serialised ``std_msgs/msg/Float32MultiArray``.

    A strict, bounds-checked reader of the CDR bytes (about 30x faster than a generic
    deserialiser, which is what lets bags load at >100k transitions/s).
    """
    buf = memoryview(raw)
    if len(buf) < 4:
        raise LayoutError("CDR message shorter than its 4-byte header")
    if buf[0] != 0 or buf[1] not in (0, 1):
        raise LayoutError("not a plain CDR encapsulation")
    endian = "<" if buf[1] == 1 else ">"
    body = buf[4:]
    pos = 0

    def need(count: int) -> None:
        if pos + count > len(body):
            raise LayoutError("CDR message truncated")

    def align(n: int) -> None:
        nonlocal pos
        pos += (-pos) % n

    def u32() -> int:
        nonlocal pos
        align(4)
        need(4)
        (value,) = struct.unpack_from(endian + "I", body, pos)
        pos += 4
        return value

    n_dims = u32()
    if n_dims > 16:
        raise LayoutError(f"implausible number of layout dimensions: {n_dims}")
    dims = []
    for _ in range(n_dims):
        length = u32()
        need(length)
        if length == 0:
            raise LayoutError("CDR string without terminator")
        label = bytes(body[pos : pos + length - 1]).decode("utf-8", errors="replace")
        pos += length
        size, stride = u32(), u32()
        dims.append((label, size, stride))
    data_offset = u32()
    count = u32()
    need(4 * count)
    # The data ends 4-byte aligned, so CDR's payload padding (to a multiple of 4) adds nothing
    # here: any byte after the data means the header does not describe the message.
    trailing = len(body) - pos - 4 * count
    if trailing:
        raise LayoutError(f"{trailing} bytes after the data (the layout says {count} values)")
    data = np.frombuffer(body, dtype=np.dtype(endian + "f4"), count=count, offset=pos)
    return dims, data_offset, data




def serialize_int32_cdr(value: int) -> bytes:
    """CDR bytes (little endian) of a ``std_msgs/msg/Int32``."""
    return b"\x00\x01\x00\x00" + struct.pack("<i", value)


def serialize_vector_cdr(values: np.ndarray, label: str) -> bytes:
    """CDR bytes (little endian) of a 1-D ``Float32MultiArray`` with one labelled dimension."""
    values = np.asarray(values, dtype="<f4").ravel()
    encoded = label.encode() + b"\x00"
    head = struct.pack("<II", 1, len(encoded)) + encoded
    head += b"\x00" * ((-len(head)) % 4)
    head += struct.pack("<IIII", values.size, values.size, 0, values.size)
    return b"\x00\x01\x00\x00" + head + values.tobytes()


class VectorParser:
    """``parse_float32_multiarray_cdr`` for a stream of messages that share one layout: a
    message of the previous one's length whose bytes before the data equal the previous
    one's is sliced, not parsed (the header holds the value count, so the length check is
    what keeps a message with extra bytes off the fast path).
    """

    def __init__(self) -> None:
        self._header = b""
        self._length = -1
        self._parsed: tuple[list[tuple[str, int, int]], int] | None = None
        self._dtype = np.dtype("<f4")

    def parse(self, raw: bytes) -> tuple[list[tuple[str, int, int]], int, np.ndarray]:
        """``(dims, data_offset, data)``; ``CodecError`` for undecodable bytes."""
        if self._parsed is not None and len(raw) == self._length and raw.startswith(self._header):
            dims, offset = self._parsed
            return dims, offset, np.frombuffer(raw, dtype=self._dtype, offset=len(self._header))
        dims, offset, data = parse_float32_multiarray_cdr(raw)
        # parse_float32_multiarray_cdr guarantees the data ends the message.
        self._header = bytes(raw[: len(raw) - 4 * len(data)])
        self._length = len(raw)
        self._parsed, self._dtype = (dims, offset), data.dtype
        return dims, offset, data


def serialize_float32_multiarray_cdr(rows: np.ndarray) -> bytes:
    """CDR bytes (little endian) of a transitions message holding ``rows``."""
    rows = np.asarray(rows, dtype="<f4")
    n_rows, width = rows.shape
    parts = [b"\x00\x01\x00\x00", struct.pack("<I", 2)]
    offset = 4  # bytes of body written so far (alignment is relative to the body)
    for label, size, stride in layout_dims(n_rows, width):
        encoded = label.encode() + b"\x00"
        chunk = struct.pack("<I", len(encoded)) + encoded
        chunk += b"\x00" * ((-(offset + len(chunk))) % 4)
        chunk += struct.pack("<II", size, stride)
        parts.append(chunk)
        offset += len(chunk)
    parts.append(struct.pack("<II", 0, rows.size))
    parts.append(rows.tobytes())
    return b"".join(parts)
