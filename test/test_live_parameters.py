"""Live parameters that must never end, stall or silence a node, over real DDS.

- ``warn_throttle`` changed at run time, twice, then bad input: every node stays alive, the
  warnings still appear on /rosout, and in robot mode each observation still gets the safe
  command.
- A hostile ``noise`` or ``mapping_file`` (keys of mixed type, YAML nested deeper than the
  parser's recursion, a directory) is refused with a one-line reason and the node keeps
  serving; in observation mode ``mapping_file`` is refused before any file is read.
- Every numeric parameter is bounded: a value outside its range (NaN, infinities, huge,
  negative, the wrong type) is refused, a value inside is taken, and the node answers after.
- Noise on a classical model is refused (the set, or the model), not counted as errors.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosutil import Graph, params
from std_msgs.msg import Float32MultiArray, Float64, Int32, String
from test_parameters import ParamClient
from test_robot_mode import Robot, policy_node

from cq2l_ros.nodes.common import IO_QOS, MODEL_QOS, TRANSITIONS_QOS, Param, float_array_msg
from cq2l_ros.nodes.robot_io import COMMAND_QOS

OBS = [0.3, -0.1, 0.2, 0.5]


class Rosout:
    """The /rosout lines of one node."""

    def __init__(self, graph: Graph, node_name: str) -> None:
        self.lines: list[str] = []
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        graph.node(f"rosout_{node_name}").create_subscription(
            Log, "/rosout", lambda m: self.lines.append(m.msg) if m.name == node_name else None, qos)

    def count(self, text: str) -> int:
        return sum(text in line for line in self.lines)


def malformed_observation() -> Float32MultiArray:
    msg = float_array_msg(OBS, "observation")
    msg.layout.dim[0].size = 99  # the layout describes 99 values, the message has 4
    return msg


def quantum_checkpoint(tmp_path) -> str:
    from cq2l_ros.learners import Learner, make_config

    return str(Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json"))


class ObservationClient:
    """Sends observations to policy_node's observation/action interface and counts the answers."""

    def __init__(self, graph: Graph, node) -> None:
        self.graph, self.node = graph, node
        user = graph.node("user")
        self.pub = user.create_publisher(Float32MultiArray, "observation", IO_QOS)
        self.actions: list[int] = []
        user.create_subscription(Int32, "action", lambda m: self.actions.append(m.data), IO_QOS)
        assert graph.spin_until(lambda: self.pub.get_subscription_count() > 0 and node.count_subscribers("action") > 0)

    def answered(self, timeout: float = 5.0) -> bool:
        """Whether one valid observation is answered."""
        count = len(self.actions)
        self.pub.publish(float_array_msg(OBS, "observation"))
        return self.graph.spin_until(lambda: len(self.actions) > count, timeout)


# ---- warn_throttle changed at run time -----------------------------------------------------------


def test_policy_observation_mode_survives_two_live_warn_throttle_changes(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=quantum_checkpoint(tmp_path))))
    log = Rosout(graph, "policy_node")
    user = ObservationClient(graph, node)
    client = ParamClient(graph, "policy_node")
    for period in (None, 1.0, 0.0):  # bad input at the start value, after one change, after a second
        if period is not None:
            assert client.set(warn_throttle=period).successful
        count = node.rejected["malformed"]
        user.pub.publish(malformed_observation())
        assert graph.spin_until(lambda c=count: node.rejected["malformed"] == c + 1, 5)
    assert graph.spin_until(lambda: log.count("observation ignored (malformed)") >= 2, 5)
    assert node.callback_errors == 0  # no warning raised inside a callback
    assert user.answered()


def test_policy_robot_mode_sends_the_safe_command_for_each_observation_across_warn_throttle_changes(graph):
    node = policy_node(graph)  # no model: every observation gets the safe command
    log = Rosout(graph, "policy_node")
    robot = Robot(graph)
    client = ParamClient(graph, "policy_node")
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)
    sent = 0
    for period in (None, 1.0, 0.0, 2.5):
        if period is not None:
            assert client.set(warn_throttle=period).successful
        for _ in range(3):
            robot.send(graph)  # asserts that its command arrives
            sent += 1
            assert robot.commands[-1].data == 0.0  # the mapping's safe command
    # Each observation gets one safe command, and each silence after it one more from the watchdog.
    assert node.safe["no_model"] == sent
    assert len(robot.commands) == sent + node.safe["silent"]
    assert node.callback_errors == 0
    assert graph.spin_until(lambda: log.count("safe command (no_model)") >= 2, 5)


def test_trainer_survives_two_live_warn_throttle_changes_and_malformed_transitions(graph):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(min_transitions=10**6)))
    log = Rosout(graph, "trainer_node")
    client = ParamClient(graph, "trainer_node")
    pub = graph.node("sender").create_publisher(Float32MultiArray, "cq2l/transitions", TRANSITIONS_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0)
    for period in (None, 1.0, 0.0):
        if period is not None:
            assert client.set(warn_throttle=period).successful
        count = trainer.rejected
        pub.publish(float_array_msg([1.0, 2.0, 3.0], "transition"))  # not a row of the task's width
        assert graph.spin_until(lambda c=count: trainer.rejected == c + 1, 5)
    assert graph.spin_until(lambda: log.count("transitions message rejected") >= 2, 5)
    assert client.get("warn_throttle") == 0.0  # still serving its parameter services


def test_recorder_survives_two_live_warn_throttle_changes_and_malformed_transitions(graph, tmp_path):
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode

    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(
        output=str(tmp_path / "bag"), obs_dim=4)))
    log = Rosout(graph, "bag_recorder_node")
    client = ParamClient(graph, "bag_recorder_node")
    pub = graph.node("sender").create_publisher(Float32MultiArray, "cq2l/transitions", TRANSITIONS_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0)
    for period in (None, 1.0, 0.0):
        if period is not None:
            assert client.set(warn_throttle=period).successful
        count = recorder.rejected
        pub.publish(float_array_msg([1.0, 2.0, 3.0], "transition"))
        assert graph.spin_until(lambda c=count: recorder.rejected == c + 1, 5)
    assert graph.spin_until(lambda: log.count("message not recorded") >= 2, 5)


def test_robot_bridge_survives_two_live_warn_throttle_changes_and_non_finite_commands(graph):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(interface="robot", rate_hz=50.0)))
    log = Rosout(graph, "gym_bridge_node")
    client = ParamClient(graph, "gym_bridge_node")
    pub = graph.node("driver").create_publisher(Float64, "cmd", COMMAND_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0)
    for period in (None, 1.0, 0.0):
        if period is not None:
            assert client.set(warn_throttle=period).successful
        count = bridge.rejected_commands
        pub.publish(Float64(data=math.nan))
        assert graph.spin_until(lambda c=count: bridge.rejected_commands == c + 1, 5)
    assert graph.spin_until(lambda: log.count("ignored: not finite") >= 2, 5)


# ---- hostile files as live values ----------------------------------------------------------------


def hostile_files(tmp_path) -> dict[str, str]:
    """Files that made the loaders raise something other than their one-line errors."""
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("1: 0.1\nfoo: 0.2\n")  # unknown keys an int and a str: sorting them is a TypeError
    deep = tmp_path / "deep.yaml"
    deep.write_text("[" * 20_000)  # deeper than the parser's recursion
    folder = tmp_path / "folder.yaml"
    folder.mkdir()
    return {"mixed": str(mixed), "deep": str(deep), "folder": str(folder)}


def assert_refused(result, name: str) -> None:
    assert not result.successful
    assert result.reason.startswith(f"parameter {name}: ") and "\n" not in result.reason
    assert len(result.reason) <= 400


def test_hostile_noise_and_mapping_files_are_refused_and_the_observation_node_serves(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=quantum_checkpoint(tmp_path))))
    user = ObservationClient(graph, node)
    client = ParamClient(graph, "policy_node")
    for kind, path in hostile_files(tmp_path).items():
        refused = client.set(noise=path)
        assert_refused(refused, "noise")
        assert node.noise is None and client.get("noise") == "", kind
        # Observation mode: refused for the switch of interface, before the file is opened.
        refused = client.set(mapping_file=path)
        assert_refused(refused, "mapping_file")
        assert "interface" in refused.reason, (kind, refused.reason)
        assert user.answered(), kind
    assert node.callback_errors == 0 and node.parameters_refused == 6


def test_hostile_mapping_files_are_refused_and_the_robot_node_keeps_its_table(graph, tmp_path):
    node = policy_node(graph)
    robot = Robot(graph)
    client = ParamClient(graph, "policy_node")
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)
    for kind, path in hostile_files(tmp_path).items():
        for name in ("mapping_file", "noise"):
            assert_refused(client.set(**{name: path}), name)
        assert node.mapping.path.endswith("robot_cartpole.yaml"), kind
        robot.send(graph)  # the safe command still comes
        assert robot.commands[-1].data == 0.0
    assert node.callback_errors == 0


# ---- bounds of every numeric parameter -----------------------------------------------------------


def node_tables() -> dict[str, tuple[Param, ...]]:
    from cq2l_ros.nodes.bag_player_node import BagPlayerNode
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode
    from cq2l_ros.nodes.policy_node import PolicyNode
    from cq2l_ros.nodes.trainer_node import TrainerNode

    return {n.__name__: n.PARAMETERS for n in (PolicyNode, TrainerNode, GymBridgeNode, BagRecorderNode, BagPlayerNode)}


def all_specs() -> list[Param]:
    return [spec for table in node_tables().values() for spec in table]


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


#: Values a hostile or careless user sets: NaN, infinities, huge, negative, the wrong type.
HOSTILE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e6, 1e-300, -0.0, 5e-324]),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([2**31, 2**32, 2**53 + 1, -1, 10**9 + 1]),
    st.booleans(),
    st.text(max_size=20),
    st.lists(st.text(max_size=5), max_size=3),
)


def test_every_numeric_parameter_has_finite_bounds_around_its_default():
    for spec in all_specs():
        if is_number(spec.default):
            assert spec.minimum is not None and math.isfinite(spec.minimum), spec.name
            assert spec.maximum is not None, spec.name
            assert spec.minimum <= spec.default <= spec.maximum, spec.name
            assert math.isfinite(spec.maximum) or spec.name == "disagreement_threshold", spec.name  # inf: never


@settings(max_examples=400)
@given(data=st.data())
def test_param_check_refuses_with_a_reason_or_returns_a_value_in_range(data):
    specs = [s for s in all_specs() if s.convert is None]  # the loaders' own inputs: the tests above
    spec = data.draw(st.sampled_from(specs))
    value = data.draw(st.one_of(HOSTILE, st.just(spec.default)))
    try:
        checked = spec.check(value)
    except ValueError as err:
        reason = str(err)
        assert reason.startswith(f"parameter {spec.name}: ") and "\n" not in reason
        return
    assert type(checked) is type(spec.default) or isinstance(spec.default, list)
    if is_number(checked):
        assert not math.isnan(checked) and spec.minimum <= checked <= spec.maximum, (spec.name, checked)
    if spec.choices:
        assert checked in spec.choices


def test_nan_and_infinities_are_refused_by_the_check_and_by_rclpy(graph):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    for spec in all_specs():
        if isinstance(spec.default, float):
            for bad in (math.nan, -math.inf) + ((math.inf,) if math.isfinite(spec.maximum) else ()):
                with pytest.raises(ValueError, match=f"parameter {spec.name}: must be"):
                    spec.check(bad)
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(min_transitions=10**6)))
    client = ParamClient(graph, "trainer_node")
    for value in (math.nan, math.inf, 1e6, 1e300, -1.0):
        assert not client.set(idle_update_slice=value).successful, value
        assert not client.set(update_slice=value).successful, value
    assert trainer.idle_slice_s == 0.02 and trainer.slice_s == 0.002
    assert client.set(idle_update_slice=1.0).successful  # the longest slice: the node still answers
    assert client.get("idle_update_slice") == 1.0


@pytest.mark.parametrize(("name", "value"), [("idle_update_slice", 1e6), ("alpha", 1e300), ("alpha", math.nan),
                                             ("gamma", math.nan), ("batch_size", 10**9), ("capacity", 10**12)])
def test_trainer_refuses_an_unbounded_value_at_start(graph, name, value):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    with pytest.raises(ValueError, match=f"parameter {name}: must be"):
        TrainerNode(context=graph.context, parameter_overrides=params(**{name: value}))


def policy_value(spec: Param):
    """Values for one policy_node parameter: hostile ones, and ones of its type and range."""
    options = [HOSTILE, st.just(spec.default)]
    if isinstance(spec.default, float):
        options.append(st.floats(min_value=spec.minimum, max_value=min(spec.maximum, 1e9)))
    elif isinstance(spec.default, bool):
        options.append(st.booleans())
    elif isinstance(spec.default, int):
        options.append(st.integers(min_value=int(spec.minimum), max_value=int(spec.maximum)))
    if spec.name == "noise":
        options.append(st.builds("depol1={}".format, st.floats(allow_nan=True, allow_infinity=True)))
    return st.one_of(options)


def test_policy_node_over_dds_refuses_or_takes_in_range_and_keeps_answering(tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    graph = Graph()
    try:
        node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
            checkpoint=quantum_checkpoint(tmp_path))))
        user = ObservationClient(graph, node)
        client = ParamClient(graph, "policy_node")
        specs = {s.name: s for s in PolicyNode.PARAMETERS}

        @settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
        @given(data=st.data())
        def one_set(data):
            spec = specs[data.draw(st.sampled_from(sorted(specs)))]
            value = data.draw(policy_value(spec))
            before = client.get(spec.name)
            try:
                Parameter(spec.name, value=value)  # a value rclpy can put in a message at all
            except TypeError:
                return
            result = client.set(**{spec.name: value})
            now = client.get(spec.name)
            if result.successful:
                assert spec.live, spec.name
                if is_number(value):
                    assert not math.isnan(now) and spec.minimum <= now <= spec.maximum, (spec.name, now)
            else:
                assert result.reason and "\n" not in result.reason, result.reason
                assert now == before or (isinstance(now, float) and math.isnan(now) and math.isnan(before))
            assert user.answered(), (spec.name, value)

        one_set()
        assert node.callback_errors == 0
    finally:
        graph.close()


# ---- noise on a classical model ------------------------------------------------------------------


def classical_checkpoint(tmp_path) -> str:
    from cq2l_ros.learners import Learner, make_config

    return str(Learner(make_config("cql_mlp", seed=1)).checkpoint().save(tmp_path / "mlp.json"))


def test_noise_is_refused_on_a_classical_model_and_the_node_keeps_answering(graph, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
        checkpoint=classical_checkpoint(tmp_path), diagnostics_period=0.1)))
    user = ObservationClient(graph, node)
    reports = []
    user.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        {kv.key: kv.value for kv in s.values} for s in m.status if "policy" in s.name), 10)
    client = ParamClient(graph, "policy_node")
    refused = client.set(noise="depol1=0.01")
    assert_refused(refused, "noise")
    assert "mlp" in refused.reason and "quantum" in refused.reason
    assert node.noise is None and client.get("noise") == ""
    assert client.set(noise="depol1=0.0").successful  # no noise at all: nothing to refuse
    for _ in range(3):
        assert user.answered()
    assert node.callback_errors == 0
    assert graph.spin_until(lambda: reports and reports[-1].get("parameters_refused") == "1", 5)
    assert "noise" in reports[-1]["last_refusal"]


def test_a_classical_model_is_refused_while_noise_is_set(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
        checkpoint=quantum_checkpoint(tmp_path), noise="depol1=0.01")))
    user = ObservationClient(graph, node)
    model_pub = user.node.create_publisher(String, "cq2l/policy_model", MODEL_QOS)
    with open(classical_checkpoint(tmp_path)) as f:
        model_pub.publish(String(data=f.read()))
    assert graph.spin_until(lambda: node.models_rejected == 1, 5)
    assert "quantum circuits only" in node.last_refusal
    assert node.model_info["kind"] == "quantum" and user.answered()  # the old model serves
    assert node.callback_errors == 0
    with pytest.raises(ValueError, match="parameter checkpoint: .*quantum circuits only"):
        PolicyNode(context=graph.context, parameter_overrides=params(
            checkpoint=classical_checkpoint(tmp_path), noise="depol1=0.01"))


# ---- the throttled log itself --------------------------------------------------------------------


def test_throttled_log_holds_back_per_kind_reads_the_period_live_and_never_raises(monkeypatch):
    import rclpy.logging

    from cq2l_ros.nodes import common

    clock = [100.0]
    monkeypatch.setattr(common.time, "monotonic", lambda: clock[0])
    lines = []

    class Recorder:
        def warning(self, text):
            lines.append(("warning", text))

        def error(self, text):
            lines.append(("error", text))

        def info(self, text):
            lines.append(("info", text))

    period = [5.0]
    log = common.ThrottledLog(Recorder(), lambda: period[0])
    assert log.warning("a", "first") and not log.warning("a", "again") and log.warning("b", "other kind")
    clock[0] += 1.0
    assert not log.warning("a", "held")
    period[0] = 0.5  # a live warn_throttle: the next line of "a" is due at once
    assert log.warning("a", "after the change")
    assert lines[-1] == ("warning", "after the change (2 more held back)")
    period[0] = 0.0
    assert all(log.error("c", "each one") for _ in range(3))

    # rclpy's own logger, every severity through one helper, the period changed between calls.
    real = common.ThrottledLog(rclpy.logging.get_logger("throttle_test"), lambda: period[0])
    for period[0] in (5.0, 1.0, 0.0, 2.0):
        clock[0] += 10.0
        real.warning("w", "w")
        real.error("e", "e")
        real.info("i", "i")

    class Broken:
        def warning(self, text):
            raise ValueError("Logging filter parameters cannot be changed between calls.")

        error = info = warning

    assert common.ThrottledLog(Broken(), 0.0).warning("x", "to stderr instead")  # no exception


def test_a_failing_logger_never_costs_the_robot_its_safe_command(graph):
    node = policy_node(graph)  # no model: the safe command
    robot = Robot(graph)
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)

    class Broken:
        def warning(self, text):
            raise RuntimeError("the logger is gone")

        error = info = warning

    node.log.logger = Broken()
    for _ in range(3):
        robot.send(graph)
        assert robot.commands[-1].data == 0.0
    assert node.safe["no_model"] == 3 and node.callback_errors == 0
