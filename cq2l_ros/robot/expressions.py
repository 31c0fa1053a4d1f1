"""Reward and episode-end expressions over a mapped observation, parsed with ``ast``.

Robot logs rarely carry a reward, so a mapping gives one as an expression such as
``"1.0 - abs(nx2)"`` or ``"abs(nx2) > 0.2095 or abs(nx0) > 2.4"``. Nothing is ever passed to
``eval``: the text is parsed with :mod:`ast` and only a whitelist of nodes is accepted —

- numbers (``True``/``False`` too) within float64's range (``1e999`` is an error: write ``inf``)
  and the constants ``pi``, ``e``, ``inf``;
- the names the caller allows (for a mapping: ``x0..x{D-1}`` for the observation, ``nx0..``
  for the next observation, and each named field ``NAME`` with ``next_NAME``);
- ``+ - * / // % **``, unary ``-``/``+``, comparisons (chains too), ``and``/``or``/``not``,
  ``A if COND else B``;
- the functions in :data:`FUNCTIONS` (``abs``, ``min``, ``max``, ``sqrt``, ``cos``, ``sin``,
  ``clip`` ...), called with positional arguments.

Anything else (attributes, subscripts, strings, lambdas, keyword arguments, unknown names)
is an :class:`ExpressionError` with a one-line message when the expression is loaded.
Evaluation is vectorised: names are bound to numpy arrays (one value per transition) and the
result is an array of the same length; a result that is not finite is an error naming the
expression and the first offending row.
"""

from __future__ import annotations

import ast
import math
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from cq2l_ros.fileio import shorten

#: Longest accepted expression text (a guard against pathological nesting).
MAX_LENGTH = 2000


def _reduce(op: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Callable[..., np.ndarray]:
    def call(*args: np.ndarray) -> np.ndarray:
        result = args[0]
        for arg in args[1:]:
            result = op(result, arg)
        return result

    return call


#: name -> (numpy function, smallest and largest number of arguments; None = any number).
FUNCTIONS: dict[str, tuple[Callable[..., np.ndarray], int, int | None]] = {
    "abs": (np.abs, 1, 1),
    "min": (_reduce(np.minimum), 2, None),
    "max": (_reduce(np.maximum), 2, None),
    "sqrt": (np.sqrt, 1, 1),
    "exp": (np.exp, 1, 1),
    "log": (np.log, 1, 1),
    "cos": (np.cos, 1, 1),
    "sin": (np.sin, 1, 1),
    "tan": (np.tan, 1, 1),
    "atan2": (np.arctan2, 2, 2),
    "tanh": (np.tanh, 1, 1),
    "sign": (np.sign, 1, 1),
    "floor": (np.floor, 1, 1),
    "ceil": (np.ceil, 1, 1),
    "clip": (np.clip, 3, 3),
    "hypot": (np.hypot, 2, 2),
}

CONSTANTS = {"pi": math.pi, "e": math.e, "inf": math.inf}

_BINARY = {
    ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.true_divide,
    ast.FloorDiv: np.floor_divide, ast.Mod: np.mod, ast.Pow: np.power,
}
_COMPARE = {
    ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater, ast.GtE: np.greater_equal,
    ast.Eq: np.equal, ast.NotEq: np.not_equal,
}


class ExpressionError(ValueError):
    """An expression that cannot be used; the message is one line."""


def _quoted(text: str) -> str:
    """The expression for a message: its repr, cut to 80 characters (texts run to ``MAX_LENGTH``)."""
    return shorten(repr(text), 80)


@dataclass(frozen=True)
class Expression:
    """A parsed, checked expression; :meth:`evaluate` computes it over arrays."""

    text: str
    tree: ast.Expression
    names: frozenset[str]

    @classmethod
    def parse(cls, text: str | float | bool, allowed: Iterable[str], what: str = "expression") -> Expression:
        """Parse and check ``text`` against the ``allowed`` names; ``ExpressionError`` otherwise.

        ``what`` names the expression in messages (e.g. ``"reward"``).
        """
        if isinstance(text, bool) or isinstance(text, (int, float)):
            if not isinstance(text, bool) and not _finite_float64(text):  # before repr: 10**5000 has none
                reason = "infinite" if isinstance(text, float) and math.isinf(text) else _beyond(text)
                raise ExpressionError(f"{what}: the number is {reason}")
            text = repr(text)
        if not isinstance(text, str):
            raise ExpressionError(f"{what}: must be a string or a number, got {type(text).__name__}")
        if not text.strip():
            raise ExpressionError(f"{what}: empty expression")
        if len(text) > MAX_LENGTH:
            raise ExpressionError(f"{what}: longer than {MAX_LENGTH} characters")
        try:
            tree = ast.parse(text.strip(), mode="eval")
        except (SyntaxError, ValueError, RecursionError, MemoryError) as err:
            reason = getattr(err, "msg", None) or type(err).__name__
            raise ExpressionError(f"{what}: cannot parse {_quoted(text)}: {shorten(reason, 100)}") from None
        allowed = frozenset(allowed)
        used: set[str] = set()
        try:
            _check(tree.body, allowed, used, what, text)
        except RecursionError:
            raise ExpressionError(f"{what}: {_quoted(text)} is nested too deeply") from None
        return cls(text, tree, frozenset(used))

    def evaluate(self, env: Mapping[str, np.ndarray | float], n: int) -> np.ndarray:
        """The value for each of ``n`` rows (float64), names bound from ``env``.

        ``ExpressionError`` if a value is not finite (e.g. ``sqrt`` of a negative number).
        """
        with np.errstate(all="ignore"):
            value = _eval(self.tree.body, env)
        value = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
        bad = np.flatnonzero(~np.isfinite(value))
        if bad.size:
            raise ExpressionError(f"{_quoted(self.text)} is {value[bad[0]]} at row {int(bad[0])} (of {n})")
        return value

    def evaluate_bool(self, env: Mapping[str, np.ndarray | float], n: int) -> np.ndarray:
        """The truth of the expression for each of ``n`` rows (nonzero is true)."""
        return self.evaluate(env, n) != 0


def _finite_float64(value: int | float) -> bool:
    """True if ``value`` is a finite float64 (a Python int may be far larger)."""
    return abs(value) <= sys.float_info.max if isinstance(value, int) else math.isfinite(value)


def _beyond(value: int | float) -> str:
    if isinstance(value, int):
        return f"an integer of {value.bit_length()} bits, beyond float64's range (about 1.8e308)"
    return "not a number (nan)" if math.isnan(value) else "beyond float64's range (write inf for infinity)"


def _check(node: ast.AST, allowed: frozenset[str], used: set[str], what: str, text: str) -> None:
    def fail(reason: str) -> None:
        raise ExpressionError(f"{what}: {_quoted(text)}: {reason}")

    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool):
            return
        if isinstance(node.value, (int, float)):
            if not _finite_float64(node.value):  # evaluated as float64: 1e999 is inf, 10**400 overflows
                fail(f"a number literal is {_beyond(node.value)}")
            return
        fail(f"only numbers are allowed, not {shorten(repr(node.value), 40)}")
    elif isinstance(node, ast.Name):
        if node.id in allowed:
            used.add(node.id)
        elif node.id not in CONSTANTS:
            if node.id in FUNCTIONS:
                fail(f"{node.id} is a function; call it")
            shown = sorted(allowed, key=lambda s: (len(s), s))
            listed = ", ".join(shown[:12]) + (", ..." if len(shown) > 12 else "")
            fail(f"unknown name {shorten(repr(node.id), 40)} (names: {listed or 'none'}; constants: pi, e, inf)")
    elif isinstance(node, ast.BinOp):
        if type(node.op) not in _BINARY:
            fail(f"operator {type(node.op).__name__} is not allowed")
        _check(node.left, allowed, used, what, text)
        _check(node.right, allowed, used, what, text)
    elif isinstance(node, ast.UnaryOp):
        if not isinstance(node.op, (ast.USub, ast.UAdd, ast.Not)):
            fail(f"operator {type(node.op).__name__} is not allowed")
        _check(node.operand, allowed, used, what, text)
    elif isinstance(node, ast.BoolOp):
        for value in node.values:
            _check(value, allowed, used, what, text)
    elif isinstance(node, ast.Compare):
        for op in node.ops:
            if type(op) not in _COMPARE:
                fail(f"comparison {type(op).__name__} is not allowed")
        for value in (node.left, *node.comparators):
            _check(value, allowed, used, what, text)
    elif isinstance(node, ast.IfExp):
        for value in (node.test, node.body, node.orelse):
            _check(value, allowed, used, what, text)
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            fail(f"unknown function {shorten(repr(name), 40)} (functions: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords or any(isinstance(a, ast.Starred) for a in node.args):
            fail(f"{node.func.id}() takes positional arguments only")
        _, least, most = FUNCTIONS[node.func.id]
        if len(node.args) < least or (most is not None and len(node.args) > most):
            count = str(least) if most == least else f"{least} or more" if most is None else f"{least}-{most}"
            fail(f"{node.func.id}() takes {count} arguments, got {len(node.args)}")
        for arg in node.args:
            _check(arg, allowed, used, what, text)
    else:
        fail(f"{type(node).__name__} is not allowed")


def _eval(node: ast.AST, env: Mapping[str, np.ndarray | float]) -> np.ndarray | float:
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return env[node.id] if node.id in env else CONSTANTS[node.id]
    if isinstance(node, ast.BinOp):
        return _BINARY[type(node.op)](_eval(node.left, env), _eval(node.right, env))
    if isinstance(node, ast.UnaryOp):
        value = _eval(node.operand, env)
        if isinstance(node.op, ast.Not):
            return np.logical_not(value).astype(float)
        return np.negative(value) if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.BoolOp):
        combine = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
        result = np.asarray(_eval(node.values[0], env)) != 0
        for value in node.values[1:]:
            result = combine(result, np.asarray(_eval(value, env)) != 0)
        return result.astype(float)
    if isinstance(node, ast.Compare):
        left = _eval(node.left, env)
        result: np.ndarray | bool = True
        for op, comparator in zip(node.ops, node.comparators):
            right = _eval(comparator, env)
            result = np.logical_and(result, _COMPARE[type(op)](left, right))
            left = right
        return np.asarray(result).astype(float)
    if isinstance(node, ast.IfExp):
        return np.where(np.asarray(_eval(node.test, env)) != 0, _eval(node.body, env), _eval(node.orelse, env))
    if isinstance(node, ast.Call):
        return FUNCTIONS[node.func.id][0](*(_eval(a, env) for a in node.args))
    raise AssertionError(f"unchecked node {type(node).__name__}")  # _check admits nothing else
