"""Reward / done expressions: a whitelist over ast, vectorised, one-line errors at load."""

from __future__ import annotations

import numpy as np
import pytest

from cq2l_ros.robot.expressions import Expression, ExpressionError

NAMES = ["x0", "x1", "nx0", "nx1", "angle", "next_angle"]
ENV = {"x0": np.array([-2.0, 0.5, 3.0]), "x1": np.array([1.0, -1.0, 0.0]),
       "nx0": np.array([0.1, 0.3, -2.5]), "nx1": np.array([0.0, 0.0, 0.0])}
ENV["angle"], ENV["next_angle"] = ENV["x1"], ENV["nx1"]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1.0", [1, 1, 1]),
        (2, [2, 2, 2]),
        ("abs(nx0) > 2.4 or abs(x1) > 0.9", [1, 1, 1]),
        ("abs(nx0) > 2.4 and x0 > 0", [0, 0, 1]),
        ("1 - x0 ** 2", [-3, 0.75, -8]),
        ("clip(x0, -1, 1)", [-1, 0.5, 1]),
        ("min(x0, x1, 0.2)", [-2, -1, 0]),
        ("max(x0, x1)", [1, 0.5, 3]),
        ("x0 if x1 > 0 else -x0", [-2, -0.5, -3]),
        ("0 < x0 < 1", [0, 1, 0]),
        ("not x1", [0, 0, 1]),
        ("-angle + next_angle", [-1, 1, 0]),
        ("sqrt(x0 * x0) + cos(0) - sin(0) + pi * 0", [3, 1.5, 4]),
        ("x0 % 2 + x0 // 2", [-1, 0.5, 2]),
        ("x0 != 3 and x0 == x0", [1, 1, 0]),
    ],
)
def test_expression_values(text, expected):
    assert Expression.parse(text, NAMES).evaluate(ENV, 3).tolist() == pytest.approx(expected)


def test_used_names_and_bool():
    expr = Expression.parse("abs(nx0) > 2.4", NAMES, "done")
    assert expr.names == {"nx0"}
    assert expr.evaluate_bool(ENV, 3).tolist() == [False, False, True]


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("__import__('os').system('true')", "unknown function"),
        ("__import__('os')", "unknown function '__import__'"),
        ("x0.real", "Attribute is not allowed"),
        ("x0[0]", "Subscript is not allowed"),
        ("'a'", "only numbers"),
        ("lambda: 1", "Lambda is not allowed"),
        ("foo + 1", "unknown name 'foo'"),
        ("abs(x0, x1)", "abs() takes 1 arguments, got 2"),
        ("min(x0)", "min() takes 2 or more arguments, got 1"),
        ("clip(x0, a_min=1, a_max=2)", "positional arguments only"),
        ("x0 @ x1", "operator MatMult is not allowed"),
        ("x0 << 1", "operator LShift is not allowed"),
        ("x0 in x1", "comparison In is not allowed"),
        ("abs", "abs is a function"),
        ("(x for x in x0)", "GeneratorExp is not allowed"),
        ("x0 +", "cannot parse"),
        ("", "empty expression"),
        ("open('f')", "unknown function 'open'"),
        ("[x0]", "List is not allowed"),
        ("x0 := 1", "cannot parse"),
    ],
)
def test_bad_expression_is_one_line(text, reason):
    with pytest.raises(ExpressionError) as info:
        Expression.parse(text, NAMES, "reward")
    message = str(info.value)
    assert "\n" not in message and message.startswith("reward: ")
    assert reason in message


def test_not_a_string():
    with pytest.raises(ExpressionError, match="must be a string or a number"):
        Expression.parse(["x0"], NAMES)


def test_deep_nesting_and_length_are_errors_not_crashes():
    with pytest.raises(ExpressionError):
        Expression.parse("-" * 1990 + "1", NAMES)
    with pytest.raises(ExpressionError, match="longer than"):
        Expression.parse("1+" * 1500 + "1", NAMES)


def test_non_finite_value_names_the_row():
    expr = Expression.parse("sqrt(x0)", NAMES)
    with pytest.raises(ExpressionError, match=r"'sqrt\(x0\)' is nan at row 0 \(of 3\)"):
        expr.evaluate(ENV, 3)
    with pytest.raises(ExpressionError, match="at row 2"):
        Expression.parse("1 / x1", NAMES).evaluate(ENV, 3)


@pytest.mark.parametrize("text", ["x0 + 1" + "0" * 400, "0x" + "f" * 300, "x0 < 1e999", "-1e400", 10 ** 400,
                                  float("nan"), float("inf")],
                         ids=["400 digits", "hex", "1e999", "-1e400", "10**400", "nan", "inf"])
def test_numbers_beyond_float64_are_refused_when_loaded(text):
    # evaluated as float64: 10**400 overflowed (OverflowError) and 1e999 became inf, rows later
    with pytest.raises(ExpressionError, match="beyond float64|not a number|infinite") as info:
        Expression.parse(text, NAMES, "reward")
    assert len(str(info.value)) < 300 and "\n" not in str(info.value)


def test_the_largest_float64_and_the_constant_inf_still_load():
    assert Expression.parse("x0 < 1.7976931348623157e308", NAMES).evaluate(ENV, 3).tolist() == [1, 1, 1]
    assert Expression.parse(10 ** 308, NAMES).evaluate(ENV, 1).tolist() == [1e308]
    assert Expression.parse("clip(x0, -inf, 0)", NAMES).evaluate(ENV, 3).tolist() == [-2, 0, 0]


def test_messages_quote_a_long_expression_briefly():
    for text in ["q" * 1900, "x0 + " * 300 + "bad", "(" * 1000 + "x0"]:
        with pytest.raises(ExpressionError) as info:
            Expression.parse(text, NAMES)
        assert len(str(info.value)) < 300, str(info.value)[:400]
