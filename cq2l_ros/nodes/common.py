"""What every node shares: QoS profiles, parameter declaration, diagnostics, the main idiom."""

from __future__ import annotations

import math
import sys
import textwrap
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from cq2l_ros.quantum.backend import forget_caught_interrupt, raised_by_interrupt

#: What rclpy raises when a signal shuts the context down while the executor builds its wait set.
RCLError = _rclpy.RCLError
#: What rcl raises for arguments after --ros-args it does not know, or cannot parse.
UnknownROSArgsError = _rclpy.UnknownROSArgsError
RCLInvalidROSArgsError = _rclpy.RCLInvalidROSArgsError

#: Relative names: in the root namespace they resolve to the contract's /cq2l/... topics.
TRANSITIONS_TOPIC = "cq2l/transitions"
MODEL_TOPIC = "cq2l/policy_model"
OBSERVATION_TOPIC = "observation"
ACTION_TOPIC = "action"
Q_VALUES_TOPIC = "q_values"
DIAGNOSTICS_TOPIC = "/diagnostics"

#: Transitions: reliable and keep-all, so a fast sender is flow-controlled instead of
#: overwriting unread samples (a depth-10 reader lost half of a burst in measurements).
TRANSITIONS_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
#: The model: latched, so a policy that starts later still gets the newest one.
MODEL_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
#: Observation / action / q_values: reliable, depth 100 (the design card says 10; at 1 kHz
#: that is 10 ms of slack, and a depth-10 writer dropped 29 of 60,000 unacknowledged samples).
IO_DEPTH = 100
IO_QOS = QoSProfile(depth=IO_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
#: Observations to the policy: reliable keep-all on the policy's reader (and a client's writer
#: that wants every observation answered), so a fast sender is flow-controlled, never overwritten.
OBSERVATION_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
#: The policy's answers: reliable keep-last with a deep history, not keep-all. A keep-all writer
#: holds every sample until all readers acknowledge it, so one reader that stops acknowledging
#: (a process stopped, a node that never spins) fills its history (5,000 samples in Fast DDS)
#: and then each publish blocks up to 100 ms and the answer is dropped, for every client
#: (measured: a healthy reader got 5,161 of 8,000 beside a stopped one; test_stalled_reader.py,
#: benchmarks/stalled_reader.py). Keep-last drops that reader's oldest unacknowledged answers
#: instead (8,000 of 8,000). The depth is 5 s of answers at 1 kHz, so a healthy reader still
#: has any sample the transport drops re-sent (a depth-100 writer lost 37 of 60,000 at 1 kHz).
#: What QoS cannot remove: while a stopped process's participant is alive (until its lease
#: ends, 15-20 s), Fast DDS spends about 0.4 ms more on each publish, whatever the history.
ANSWER_DEPTH = 5000
ANSWER_QOS = QoSProfile(depth=ANSWER_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def bounds_text(low: float | None, high: float | None) -> str:
    """A range in words: '>= low and <= high' (an unbounded side left out)."""
    return " and ".join(b for b in (f">= {low}" if low is not None else "",
                                    f"<= {high}" if high not in (None, math.inf) else "") if b)


#: The longest reason a refused parameter set or a failed load is reported with (a hostile
#: value's error can carry its whole expanded text).
MAX_REASON_CHARS = 300


def one_line(err: BaseException) -> str:
    """``err`` as one short line: its first line, at most ``MAX_REASON_CHARS`` characters, with
    its type named unless it is a ``ValueError`` (the package's own one-line errors).
    """
    lines = str(err).strip().splitlines()
    text = lines[0] if lines else ""
    if not isinstance(err, ValueError) or not text:
        text = f"{type(err).__name__}: {text}" if text else type(err).__name__
    return text if len(text) <= MAX_REASON_CHARS else text[: MAX_REASON_CHARS - 3] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _of_type(kind: Parameter.Type, value: Any) -> bool:
    """Whether ``value`` is of the parameter type ``kind`` (as rclpy, without dynamic typing, requires)."""
    if kind == Parameter.Type.BOOL:
        return isinstance(value, bool)
    if kind == Parameter.Type.INTEGER:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == Parameter.Type.DOUBLE:
        return isinstance(value, float)
    if kind == Parameter.Type.STRING:
        return isinstance(value, str)
    if kind == Parameter.Type.STRING_ARRAY:
        return isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
    return True  # types no table of the package declares


@dataclass(frozen=True)
class Param:
    """One node parameter: the single source of its declaration, its validation and its ``--help`` line.

    ``live`` parameters take effect on ``ros2 param set``: the value is checked (type and
    range by rclpy from the descriptor and again here, ``choices`` and ``convert`` here), then
    stored in the node attribute ``attribute`` (if given) and handed to ``on_change(node,
    value)`` (if given). Every other parameter is declared read-only, so a set is refused with
    a reason. Every number has a ``minimum`` and a ``maximum`` (NaN is always refused; an
    infinity only where a bound is one), so no value can stall or overflow the node.
    ``admit(node, value)`` checks a raw value against the running node before ``convert``
    reads anything (e.g. a switch of interface, refused before a file is opened); it runs on
    every set, not at start. ``convert`` turns the raw value into the one used (e.g. a noise
    string into a model) and raises ``ValueError`` with a reason to refuse it; it runs at start
    and on every set. ``validate(node, value)`` checks a converted value against the running
    node (e.g. that a new robot mapping fits the served model) and raises ``ValueError`` to
    refuse it; it runs on every set, not at start (where the node is still being built). Any
    other exception from these is a refusal too, with its one-line reason: a hostile value
    must never end the node.
    """

    name: str
    default: Any
    description: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] = ()
    live: bool = False
    attribute: str | None = None
    convert: Callable[[Any], Any] | None = None
    on_change: Callable[[Any, Any], None] | None = None
    validate: Callable[[Any, Any], None] | None = None
    admit: Callable[[Any, Any], None] | None = None

    def __post_init__(self) -> None:
        if self.live and self.attribute is None and self.on_change is None:
            raise TypeError(f"live parameter {self.name} needs an attribute or an on_change to take effect")
        if _is_number(self.default) and (self.minimum is None or self.maximum is None
                                         or not math.isfinite(self.minimum)):
            raise TypeError(f"numeric parameter {self.name} needs a finite minimum and a maximum")

    @property
    def type(self) -> Parameter.Type:
        """The ROS parameter type (an empty list default is a string array)."""
        if isinstance(self.default, list) and not self.default:
            return Parameter.Type.STRING_ARRAY
        return Parameter.Type.from_parameter_value(self.default)

    def check(self, value: Any) -> Any:
        """The value to use, after the checks of this table (range, choices, ``convert``);
        ``ValueError`` with a one-line reason if refused, whatever ``convert`` raised.
        """
        kind = self.type
        if not _of_type(kind, value):
            raise ValueError(f"parameter {self.name}: must be {_TYPE_NAMES.get(kind, kind.name)}, got {value!r}")
        if _is_number(value):
            # rclpy accepts values within a relative 1e-6 of a bound: the range is checked here
            # too, exactly, and NaN (which compares false with any bound) explicitly.
            if value != value or not self.minimum <= value <= self.maximum:
                raise ValueError(f"parameter {self.name}: must be {self.range_text()}, got {value!r}")
        if self.choices and value not in self.choices:
            raise ValueError(f"parameter {self.name}: must be one of {', '.join(self.choices)}, got {value!r}")
        if self.convert is None:
            return value
        try:
            return self.convert(value)
        except Exception as err:  # noqa: BLE001 - a hostile value (deep YAML, a device) is refused, not fatal
            raise ValueError(f"parameter {self.name}: {one_line(err)}") from None

    def range_text(self) -> str:
        """The allowed values in words ('' if any value of the type is)."""
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        return bounds_text(self.minimum, self.maximum)

    def descriptor(self) -> ParameterDescriptor:
        """The ``ParameterDescriptor``: description, range, read-only unless live."""
        descriptor = ParameterDescriptor(description=self.description, read_only=not self.live,
                                         additional_constraints=self.range_text() if self.choices else "")
        low, high, kind = self.minimum, self.maximum, self.type
        if low is None and high is None:
            return descriptor
        if kind == Parameter.Type.INTEGER:
            descriptor.integer_range = [IntegerRange(
                from_value=int(low if low is not None else -(2**31)),
                to_value=int(high if high is not None else 2**31 - 1), step=0,
            )]
        elif kind == Parameter.Type.DOUBLE:
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(low if low is not None else -1e300),
                to_value=float(high if high is not None else 1e300), step=0.0,
            )]
        return descriptor


#: How long a repeated warning of one kind is held back unless the node says otherwise.
DEFAULT_WARN_PERIOD = 5.0
#: The longest a node may hold back a repeated warning (an hour).
MAX_WARN_PERIOD = 3600.0
#: ``warn_throttle``, the same in every node that warns about what it receives.
WARN_THROTTLE = Param("warn_throttle", DEFAULT_WARN_PERIOD, "seconds between repeated warnings of one kind "
                      "(0: every one)", minimum=0.0, maximum=MAX_WARN_PERIOD, live=True, attribute="warn_period")


def log_line(logger: Any, severity: str, text: str) -> None:
    """``text`` through ``logger`` at ``severity`` ("info", "warning" or "error"); a logging call
    that fails writes the line to stderr instead, so logging can never end a callback.

    Each severity is called from its own line: rclpy keeps one context per calling line and
    refuses a change of severity at one.
    """
    try:
        if severity == "error":
            logger.error(text)
        elif severity == "warning":
            logger.warning(text)
        else:
            logger.info(text)
    except Exception as err:  # noqa: BLE001 - e.g. the context shut down under the logger
        try:
            print(f"[{severity.upper()}] {text} (logger failed: {type(err).__name__})", file=sys.stderr)
        except Exception:  # noqa: BLE001, S110 - stderr closed: nothing left to tell
            pass


class ThrottledLog:
    """Warnings and errors held back per ``key``: at most one per ``period()`` seconds (the
    period read at each call, so a live ``warn_throttle`` takes effect at once), on the
    monotonic clock; the next one that goes out says how many were held back.

    rclpy's own ``throttle_duration_sec`` keeps the first duration of each calling line and
    raises ``ValueError`` once it changes, inside whatever callback logs next; this calls the
    logger with no filter arguments (``log_line``), so it never raises.
    """

    #: Kinds remembered at most (then forgotten at once, so a line of each may go out again).
    MAX_KINDS = 1024

    def __init__(self, logger: Any, period: Callable[[], float] | float = DEFAULT_WARN_PERIOD) -> None:
        self.logger = logger
        self._period = period if callable(period) else (lambda: period)
        self._last: dict[str, float] = {}  # key -> when its last line went out
        self._held: dict[str, int] = {}  # key -> lines held back since

    def warning(self, key: str, text: str) -> bool:
        """Log ``text`` as a warning unless one of ``key`` went out within the period; whether it did."""
        return self._log("warning", key, text)

    def error(self, key: str, text: str) -> bool:
        """Log ``text`` as an error unless one of ``key`` went out within the period; whether it did."""
        return self._log("error", key, text)

    def info(self, key: str, text: str) -> bool:
        """Log ``text`` as information unless one of ``key`` went out within the period; whether it did."""
        return self._log("info", key, text)

    def _log(self, severity: str, key: str, text: str) -> bool:
        now = time.monotonic()
        last = self._last.get(key)
        try:
            period = float(self._period())
        except Exception:  # noqa: BLE001 - the node is still being built: its attribute is not there yet
            period = DEFAULT_WARN_PERIOD
        if last is not None and now - last < period:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        held = self._held.pop(key, 0)
        if len(self._last) >= self.MAX_KINDS and key not in self._last:  # keys built from input: stay bounded
            self._last.clear()
            self._held.clear()
        self._last[key] = now
        log_line(self.logger, severity, f"{text} ({held} more held back)" if held else text)
        return True


#: Parameters rclpy declares and manages itself (it applies use_sim_time on a set).
RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")


def declare_parameters(node: Node, specs: Sequence[Param], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` (``defaults`` replace a spec's default, e.g. one read from a
    checkpoint) and return their values by name, after ``Param.check``; each spec with an
    ``attribute`` also sets it on the node. The first call registers the one set-parameters
    callback that validates and applies live changes. A value of the wrong type or outside
    the range (from a params file, ``-p`` or a launch file) is a ``ValueError`` with a one-line
    reason, which ``run`` reports with exit code 2.
    """
    table: dict[str, Param] | None = getattr(node, "_cq2l_parameters", None)
    if table is None:
        table = {}
        node._cq2l_parameters = table
        node.add_on_set_parameters_callback(lambda params: _on_set_parameters(node, table, params))
    values = {}
    for spec in specs:
        default = (defaults or {}).get(spec.name, spec.default)
        limits = (spec.minimum, spec.maximum)
        kind = Parameter.Type.STRING_ARRAY if isinstance(default, list) and not default else default
        value = _declare(node, spec.name, kind, spec.descriptor(), limits).value
        if spec.type == Parameter.Type.STRING_ARRAY:
            value = list(value) if value is not None else []
        value = spec.check(value)
        table[spec.name] = spec
        if spec.attribute is not None:
            setattr(node, spec.attribute, value)
        values[spec.name] = value
    return values


def _on_set_parameters(node: Node, table: dict[str, Param], params: list[Parameter]) -> SetParametersResult:
    """Refuse a set that is not live or not valid, naming why; else apply all of it (all or nothing).

    Whatever a check or a change raises is a refusal with a one-line reason (logged once),
    never an exception in the executor, which would end the node.
    """
    accepted = []
    for param in params:
        if not node.has_parameter(param.name) or param.name in RCLPY_PARAMETERS:
            continue  # being declared (checked by declare_parameters), or rclpy's own
        spec = table.get(param.name)
        if spec is None or not spec.live:
            return _refuse(node, f"parameter {param.name} is read-only: fixed at start")
        try:
            if spec.admit is not None:
                spec.admit(node, param.value)
            value = spec.check(param.value)
            if spec.validate is not None:
                spec.validate(node, value)
        except Exception as err:  # noqa: BLE001 - any failure of a check refuses the value
            reason = one_line(err)
            if not reason.startswith(f"parameter {spec.name}: "):
                reason = f"parameter {spec.name}: {reason}"
            return _refuse(node, reason)
        accepted.append((spec, value, param.value))
    for spec, value, given in accepted:
        previous = getattr(node, spec.attribute, None) if spec.attribute is not None else None
        try:
            if spec.attribute is not None:
                setattr(node, spec.attribute, value)
            if spec.on_change is not None:
                spec.on_change(node, value)
        except Exception as err:  # noqa: BLE001 - a change that fails leaves the node as it was
            if spec.attribute is not None:
                setattr(node, spec.attribute, previous)
            return _refuse(node, f"parameter {spec.name}: not applied ({one_line(err)})")
        shown = repr(given)  # as given, not as converted
        shown = shown if len(shown) <= MAX_REASON_CHARS else shown[: MAX_REASON_CHARS - 3] + "..."
        log_line(node.get_logger(), "info", f"parameter {spec.name} set to {shown}")
    return SetParametersResult(successful=True)


def _refuse(node: Node, reason: str) -> SetParametersResult:
    """A refused set: counted and kept on the node (``parameters_refused``, ``last_refusal``), logged, returned."""
    node.parameters_refused = getattr(node, "parameters_refused", 0) + 1
    node.last_refusal = reason
    log_line(node.get_logger(), "warning", f"refused: {reason}")
    return SetParametersResult(successful=False, reason=reason)


#: How a parameter type is named in errors.
_TYPE_NAMES = {
    Parameter.Type.BOOL: "a bool (true/false)", Parameter.Type.INTEGER: "an integer",
    Parameter.Type.DOUBLE: "a floating-point number (e.g. 1.0)", Parameter.Type.STRING: "a string",
    Parameter.Type.BYTE_ARRAY: "a list of bytes", Parameter.Type.BOOL_ARRAY: "a list of bools",
    Parameter.Type.INTEGER_ARRAY: "a list of integers", Parameter.Type.DOUBLE_ARRAY: "a list of numbers",
    Parameter.Type.STRING_ARRAY: "a list of strings (e.g. ['a', 'b'])",
}


def _declare(node: Node, name: str, default: Any, descriptor: ParameterDescriptor,
             limits: tuple[float | None, float | None]) -> Parameter:
    expected = default if isinstance(default, Parameter.Type) else Parameter.Type.from_parameter_value(default)
    try:
        return node.declare_parameter(name, default, descriptor)
    except InvalidParameterTypeException as err:
        given = getattr(node, "_parameter_overrides", {}).get(name)  # the refused value (rclpy keeps no other copy)
        got = f", got {given.value!r} ({_TYPE_NAMES.get(given.type_, given.type_.name)})" if given is not None else ""
        raise ValueError(f"parameter {name}: must be {_TYPE_NAMES.get(expected, expected.name)}{got}") from err
    except InvalidParameterValueException as err:
        given = getattr(node, "_parameter_overrides", {}).get(name)
        bounds = bounds_text(*limits)
        got = f", got {given.value!r}" if given is not None else ""
        raise ValueError(f"parameter {name}: must be {bounds or 'valid'}{got}") from err


def diagnostic_array(
    node: Node, name: str, values: dict[str, Any], level: bytes = DiagnosticStatus.OK, message: str = "ok"
) -> DiagnosticArray:
    """A ``DiagnosticArray`` with one status of ``values`` as key-value pairs."""
    array = DiagnosticArray()
    array.header.stamp = node.get_clock().now().to_msg()
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=node.get_fully_qualified_name())
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    array.status = [status]
    return array


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def float_array_msg(values, label: str):
    """A 1-D ``Float32MultiArray`` message."""
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    msg = Float32MultiArray()
    values = [float(v) for v in values]
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
    msg.data = values
    return msg


HELP_FLAGS = frozenset({"-h", "--help"})


def _ros_args_error(err: Exception) -> str:
    """The reason rcl gives, in one line, without its C source locations."""
    if isinstance(err, UnknownROSArgsError):
        unknown = str(err).strip("[]").replace("'", "")
        return f"unknown ROS argument(s) after --ros-args: {unknown}"
    text = str(err).split(", at /")[0]
    return text.replace("Failed to parse ROS arguments: ", "malformed ROS arguments: ")


def _type_name(kind: Parameter.Type) -> str:
    return kind.name.lower().replace("_array", " array")


def node_help(node_factory: Callable[..., Node]) -> str:
    """A node's usage, purpose and parameters (type, default, range, live or read-only,
    description), from the same ``PARAMETERS`` table the node declares.
    """
    module = sys.modules.get(getattr(node_factory, "__module__", ""))
    doc = (module.__doc__ or "").strip() if module else ""
    head, _, summary = doc.split("\n\n")[0].partition(": ")  # "policy_node: answers ..."
    program = head if summary and " " not in head else getattr(node_factory, "__name__", "node")
    summary = summary.replace("\n", " ")
    summary = summary[:1].upper() + summary[1:]
    lines = [f"usage: {program} [-h] [--ros-args -p NAME:=VALUE ... --params-file FILE -r FROM:=TO ...]", ""]
    if summary:
        lines += textwrap.wrap(summary, 96) + [""]
    specs: Sequence[Param] = getattr(node_factory, "PARAMETERS", ())
    lines.append("parameters (live: takes effect on `ros2 param set`; read-only: fixed at start, a set is refused):")
    for spec in specs:
        default = spec.default if not isinstance(spec.default, str) else repr(spec.default)
        facts = [_type_name(spec.type), f"default {default}", spec.range_text(), "live" if spec.live else "read-only"]
        lines.append(f"  {spec.name} ({', '.join(f for f in facts if f)})")
        lines += textwrap.wrap(spec.description, 92, initial_indent="      ", subsequent_indent="      ")
    lines += ["", "Also rclpy's use_sim_time (bool, default False): take time from /clock."]
    return "\n".join(lines)


def run(node_factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """The Jazzy main idiom: init, spin until Ctrl-C / SIGTERM / shutdown, clean up.

    ``-h`` / ``--help`` (anywhere, also after ``--ros-args``) prints ``node_help`` and returns
    0 without starting the node; unknown or malformed ROS arguments, and arguments that are
    not ROS arguments, are a one-line error and exit code 2.

    A node may define ``on_shutdown()`` (called once, before destruction), ``exit_code``, and
    ``done`` (an ``rclpy.task.Future``; spinning stops when it completes). Exit codes: 2 for a
    ``ValueError`` while the node is built (bad parameters or inputs, one line), 1 for any
    exception while it runs (with its traceback: a bug, not a bad start).
    """
    args = list(args if args is not None else sys.argv)
    if HELP_FLAGS & set(args[1:]):  # anywhere, also after --ros-args (rcl would refuse it)
        print(node_help(node_factory))
        return 0
    try:
        extra = remove_ros_args(args)[1:]
    except (UnknownROSArgsError, RCLInvalidROSArgsError) as err:
        print(f"error: {_ros_args_error(err)} (see --help)", file=sys.stderr)
        return 2
    if extra:
        print(f"error: unrecognised argument(s): {' '.join(extra)} (parameters go after --ros-args as "
              f"-p name:=value; see --help)", file=sys.stderr)
        return 2
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        try:
            node = node_factory()
        except ValueError as err:  # bad parameters or inputs found at start-up
            print(f"error: {err}", file=sys.stderr)
            code = 2
        if node is not None:
            done = getattr(node, "done", None)  # nodes with a finite job finish a Future
            if done is not None:
                rclpy.spin_until_future_complete(node, done)
            else:
                rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if rclpy.ok():  # a real error, not a signal racing the executor's wait
            raise
    except Exception as err:  # noqa: BLE001 - raised at run time (by a callback): not a start-up error
        if not raised_by_interrupt(err):  # Ctrl-C inside a compiled kernel is still Ctrl-C
            traceback.print_exc()
            print(f"error: {type(err).__name__} at run time: {err}", file=sys.stderr)
            code = 1
    finally:
        if node is not None:
            hook = getattr(node, "on_shutdown", None)
            if hook is not None:
                hook()
            code = code or int(getattr(node, "exit_code", 0))
            node.destroy_node()
        rclpy.try_shutdown()
    forget_caught_interrupt()  # a Ctrl-C handled above ends the process with ``code``, not SIGINT
    return code

