"""A single-qubit data re-uploading circuit with adjoint gradients.

Every gate is a rotation ``exp(-i t P / 2)`` about one Pauli axis ``P`` with a per-sample
angle ``t`` (shared angles are simply broadcast), so a circuit is a list of axes and an
angle matrix of shape ``(B, G)``. Readouts are ``<Z>``, ``<X>``, ``<Y>``.

A gate ``cos(t/2) - i sin(t/2) P`` is the unit quaternion ``(cos(t/2), sin(t/2) e_P)`` (with
``-iX, -iY, -iZ`` as the units i, j, k), so the circuit is a product of quaternions and the
Bloch vector after it is the rotation of ``e_z`` by that product. All gates of a batch are
multiplied at once, in ``log2(G)`` vectorised steps: a pairwise reduction for the forward
pass, an inclusive prefix scan when the backward pass needs the state after every gate.
"""

from __future__ import annotations

import numpy as np

AXES = ("X", "Y", "Z")
READOUTS = ("Z", "X", "Y")

# Hamilton product as one matrix: (a * b)[k] = sum_ij _PRODUCT[k, 4 i + j] a[i] b[j].
_PRODUCT = np.zeros((4, 16))
for _i, _j, _k, _sign in [(0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
                          (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
                          (0, 2, 2, 1), (2, 0, 2, 1), (3, 1, 2, 1), (1, 3, 2, -1),
                          (0, 3, 3, 1), (3, 0, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1)]:
    _PRODUCT[_k, 4 * _i + _j] = _sign


def _multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of quaternion arrays ``(4, ...)`` (``a`` the later gates)."""
    outer = a[:, None] * b[None, :]
    return (_PRODUCT @ outer.reshape(16, -1)).reshape((4,) + outer.shape[2:])


def _prefix_products(q: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
    """Inclusive scan ``out[:, g] = q[:, g] * ... * q[:, 0]`` over axis 1, in 2 log2(G) steps;
    ``pairs``, if given, are the products ``q[:, 2k+1] * q[:, 2k]`` already made.
    """
    n = q.shape[1]
    if n == 1:
        return q
    if pairs is None:
        pairs = _multiply(q[:, 1::2], q[:, : n - 1 : 2])
    pairs = _prefix_products(pairs)  # now pairs[k]: gates 0..2k+1
    out = np.empty_like(q)
    out[:, 0] = q[:, 0]
    out[:, 1::2] = pairs
    out[:, 2::2] = _multiply(q[:, 2::2], pairs[:, : (n - 1) // 2])
    return out


def _rotation(q: np.ndarray) -> np.ndarray:
    """The 3x3 rotation of the Bloch sphere by quaternions ``q`` ``(4, ...)``: ``(3, 3, ...)``."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _row_times(axis: int, w, x, y, z, u_x, u_y) -> np.ndarray:
    """``R(q)[axis, 0] u_x + R(q)[axis, 1] u_y`` of ``_rotation`` for quaternion components."""
    if axis == 0:
        return (1 - 2 * (y * y + z * z)) * u_x + 2 * (x * y - w * z) * u_y
    if axis == 1:
        return 2 * (x * y + w * z) * u_x + (1 - 2 * (x * x + z * z)) * u_y
    return 2 * (x * z - w * y) * u_x + 2 * (y * z + w * x) * u_y


class SingleQubitCircuit:
    """One qubit, gates ``axes[g]`` with angles ``angles[:, g]``, read out on ``n_readouts`` axes."""

    def __init__(self, axes: list[str], n_readouts: int) -> None:
        if any(axis not in AXES for axis in axes):
            raise ValueError(f"gate axes must be among {AXES}, got {axes!r}")
        if not 1 <= n_readouts <= len(READOUTS):
            raise ValueError(f"a single qubit has at most 3 readouts (Z, X, Y), got {n_readouts}")
        self.axes = list(axes)
        self.n_readouts = n_readouts
        self._axis_index = np.array([AXES.index(axis) for axis in self.axes], dtype=np.intp)
        self._gates_by_axis = [np.flatnonzero(self._axis_index == k) for k in range(3)]
        # For _gate_pairs: the unit of each gate of a pair and the signed unit of their product.
        self._pair_count = len(self.axes) // 2
        self._pair_later = 1 + self._axis_index[1 : 2 * self._pair_count : 2]
        self._pair_earlier = 1 + self._axis_index[0 : 2 * self._pair_count : 2]
        units = _PRODUCT[:, 4 * self._pair_later + self._pair_earlier]  # (4, pairs): one +-1 each
        self._pair_both = np.argmax(units != 0, axis=0)
        self._pair_sign = units[self._pair_both, np.arange(self._pair_count)]

    def _trig(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cosine and sine of every half angle, each ``(G, B)``."""
        half = 0.5 * np.asarray(angles, dtype=float).T
        cos, sin = np.empty_like(half), np.empty_like(half)
        # Angles shared by the batch (the trained ones) need their cosine and sine only once.
        shared = np.all(half == half[:, :1], axis=1)
        for rows, values in ((shared, half[shared, :1]), (~shared, half[~shared])):
            if rows.any():
                cos[rows], sin[rows] = np.cos(values), np.sin(values)
        return cos, sin

    def _gates(self, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """Every gate's quaternion ``(cos, sin e_axis)``, ``(4, G, B)``."""
        q = np.zeros((4,) + cos.shape)
        q[0] = cos
        q[1 + self._axis_index, np.arange(cos.shape[0])] = sin
        return q

    def _gate_pairs(self, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """Products of gates ``2k+1`` and ``2k``, ``(4, G // 2, B)``: four terms, not sixteen."""
        n = self._pair_count
        c1, s1, c2, s2 = cos[1 : 2 * n : 2], sin[1 : 2 * n : 2], cos[0 : 2 * n : 2], sin[0 : 2 * n : 2]
        pairs = np.zeros((4, n) + cos.shape[1:])
        index = np.arange(n)
        pairs[0] = c1 * c2
        pairs[self._pair_later, index] = s1 * c2
        pairs[self._pair_earlier, index] += c1 * s2
        pairs[self._pair_both, index] += self._pair_sign[:, None] * (s1 * s2)
        return pairs

    def _expectations(self, total: np.ndarray) -> np.ndarray:
        w, x, y, z = total
        values = [1 - 2 * (x * x + y * y), 2 * (x * z + w * y), 2 * (y * z - w * x)]
        return np.stack(values[: self.n_readouts], axis=1)

    def forward(self, angles: np.ndarray, keep: bool = False):
        """Expectations ``(B, n_readouts)``; with ``keep`` also the cache for ``backward``."""
        cos, sin = self._trig(angles)
        if len(self.axes) == 1:
            total = self._gates(cos, sin)
            return self._expectations(total[:, 0]), (total if keep else None)
        pairs = self._gate_pairs(cos, sin)
        if keep:
            prefix = _prefix_products(self._gates(cos, sin), pairs)
            return self._expectations(prefix[:, -1]), prefix
        if len(self.axes) % 2:
            last = np.zeros((4, 1) + cos.shape[1:])
            last[0, 0], last[1 + self._axis_index[-1], 0] = cos[-1], sin[-1]
            pairs = np.concatenate([pairs, last], axis=1)
        q = pairs
        while q.shape[1] > 1:  # pairwise: (q1 q0), (q3 q2), ...; an odd last one waits a step
            pairs = _multiply(q[:, 1::2], q[:, : q.shape[1] - 1 : 2])
            q = np.concatenate([pairs, q[:, -1:]], axis=1) if q.shape[1] % 2 else pairs
        return self._expectations(q[:, 0]), None

    def backward(self, cache, d_expectations: np.ndarray) -> np.ndarray:
        """Gradient of ``sum(d_expectations * expectations)`` w.r.t. the angles, ``(B, G)``."""
        prefix = cache  # (4, G, B): the product of gates 0..g
        weights = np.zeros((3, prefix.shape[2]))  # the observable's Bloch vector, (x, y, z)
        weights[[2, 0, 1][: self.n_readouts]] = np.asarray(d_expectations, dtype=float).T
        # With r_g = R(P_g) e_z and the back-propagated observable l_g = R(P_g) v, v = R(P)^T w:
        # d/dt_g = n_g . (r_g x l_g) = (R(P_g) (e_z x v))[axis_g], and e_z x v = (-v_y, v_x, 0).
        v = np.einsum("ijb,ib->jb", _rotation(prefix[:, -1]), weights)
        u_x, u_y = -v[1], v[0]
        grads = np.empty(prefix.shape[1:])
        for axis, gates in enumerate(self._gates_by_axis):
            if gates.size:
                w, x, y, z = prefix[:, gates]
                grads[gates] = _row_times(axis, w, x, y, z, u_x, u_y)
        return grads.T
