"""Robot-mode safety over real DDS: policy_node's watchdog (silence beyond max_age), unstamped
messages, a mapping checked against the live robot (at start: one line and exit; later: ERROR and
the safe command), live mappings checked before they serve, and the simulated robot's own
command timeout when the policy dies.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rosutil import Graph, params
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64
from test_live_mapping import variant
from test_parameters import ParamClient
from test_robot_mode import MAPPING, Robot, joint_state, policy_node

from cq2l_ros.nodes.robot_io import COMMAND_QOS

MAX_AGE = 0.1  # the bundled mapping's
PERIOD = 0.02  # a 50 Hz robot


@pytest.fixture
def checkpoint(tmp_path):
    from cq2l_ros.learners import Learner, make_config

    return str(Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json"))


class StreamingRobot(Robot):
    """A robot publishing its joint states every ``PERIOD`` while ``running``; commands with their arrival times."""

    def __init__(self, graph: Graph, stamped: bool = True, names=("cart", "pole")) -> None:
        super().__init__(graph)
        self.arrivals: list[tuple[float, float]] = []  # (time, command) of each command, as it came
        self.node.create_subscription(Float64, "cmd", lambda m: self.arrivals.append((time.monotonic(), m.data)),
                                      COMMAND_QOS)
        self.running, self.stamped, self.names = False, stamped, names
        self.published_at = None
        self.published: list[float] = []
        self.node.create_timer(PERIOD, self.tick)

    def tick(self) -> None:
        if not self.running:
            return
        msg = joint_state(self.node, names=self.names)
        if not self.stamped:
            msg.header.stamp.sec = msg.header.stamp.nanosec = 0
        self.pub.publish(msg)
        self.published_at = time.monotonic()
        self.published.append(self.published_at)


def diagnostics(graph: Graph) -> list[tuple[int, str, dict]]:
    """(level, message, values) of each policy status on /diagnostics, as they come."""
    reports = []
    graph.node("monitor").create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        (level(s.level), s.message, {kv.key: kv.value for kv in s.values}) for s in m.status if "policy" in s.name), 10)
    return reports


def level(value) -> int:
    return int.from_bytes(value, "little") if isinstance(value, bytes) else int(value)


def wait_matched(graph: Graph, node, robot: Robot) -> None:
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)


def test_silent_joint_states_get_the_safe_command_within_max_age_and_raise_diagnostics(graph, checkpoint):
    node = policy_node(graph, checkpoint=checkpoint, diagnostics_period=0.1)
    robot = StreamingRobot(graph)
    reports = diagnostics(graph)
    wait_matched(graph, node, robot)
    robot.running = True
    assert graph.spin_until(lambda: len(robot.commands) >= 25, 10)
    # The first message after start is judged like any other: a fresh state, the policy's command.
    assert robot.commands[0].data in (-1.0, 1.0) and node.safe["stale"] == 0
    robot.running = False  # the robot's joint_states stop
    count = len(robot.commands)
    assert graph.spin_until(lambda: node.safe["silent"] == 1, 5)
    assert graph.spin_until(lambda: len(robot.commands) > count, 1)
    assert robot.commands[-1].data == 0.0
    last = robot.published_at
    assert graph.spin_until(lambda: any(t > last and c == 0.0 for t, c in robot.arrivals), 1)
    delay = min(t for t, c in robot.arrivals if t > last and c == 0.0) - last
    print(f"safe command {delay:.3f}s after the last state")
    assert delay <= MAX_AGE + PERIOD + 0.03, f"safe command {delay:.3f}s after the last state"
    assert graph.spin_until(lambda: reports and reports[-1][2].get("safe_silent") == "1"
                            and reports[-1][0] == level(DiagnosticStatus.WARN), 2)
    assert "no observation" in reports[-1][1]
    assert graph.spin_until(lambda: reports[-1][0] == level(DiagnosticStatus.ERROR), 3)  # after 10 x max_age
    assert node.safe["silent"] == 1  # once per silence: the driver holds it
    robot.running = True  # the robot is back: served again, and a new silence is a new one
    assert graph.spin_until(lambda: node.commands > 25 and reports[-1][0] == level(DiagnosticStatus.OK), 5)
    robot.running = False
    assert graph.spin_until(lambda: node.safe["silent"] == 2, 5)


def test_unstamped_messages_are_taken_at_their_arrival_with_one_warning(graph, checkpoint, capfd):
    node = policy_node(graph, checkpoint=checkpoint)
    robot = StreamingRobot(graph, stamped=False)
    wait_matched(graph, node, robot)
    robot.running = True
    assert graph.spin_until(lambda: node.commands >= 10, 10)
    robot.running = False
    assert node.safe["stale"] == 0 and node.inputs.unstamped >= 10
    assert all(c.data in (-1.0, 1.0) for c in robot.commands[:10])
    graph.spin_for(0.2)
    assert capfd.readouterr().err.count("header stamp unset") == 1


def start_mapping_error(mapping: str, checkpoint: str, robot: Robot) -> tuple[str, int]:
    """A policy node with ``mapping`` beside ``robot``: it ends (code 2) without a safe command; the
    reason and the commands it published (none reach the robot: their type is not the robot's).
    """
    graph = Graph()  # a participant of its own: one participant cannot hold a topic under two types
    try:
        node = policy_node(graph, mapping_file=mapping, checkpoint=checkpoint)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not node.done.done():
            robot.pub.publish(joint_state(robot.node))
            graph.spin_for(PERIOD)
        assert node.done.done() and node.exit_code == 2
        assert sum(node.safe.values()) == 0
        return node.done.result(), node.commands
    finally:
        graph.close()


def test_a_mapping_that_does_not_fit_the_robot_at_start_ends_the_node(graph, tmp_path, checkpoint):
    robot = Robot(graph)  # a JointState publisher and a Float64 subscriber
    typo = variant(tmp_path, "typo.yaml", ("position.pole", "position.polle"))
    reason, commands = start_mapping_error(typo, checkpoint, robot)
    assert "no joint 'polle'" in reason and commands == 0
    # The observation input only: an Imu has no effort to report the applied push in.
    imu = variant(tmp_path, "imu.yaml", ("      type: sensor_msgs/msg/JointState\n", "      type: sensor_msgs/msg/Imu\n"),
                  ("  applied: {topic: joint_states, type: sensor_msgs/msg/JointState, field: effort.cart, "
                   "scale: 10.0}\n", ""),
                  ("[position.cart, velocity.cart, position.pole, velocity.pole]",
                   "[angular_velocity.x, angular_velocity.y, angular_velocity.z, linear_acceleration.x]"))
    reason, commands = start_mapping_error(imu, checkpoint, robot)
    assert commands == 0  # no JointState reaches an Imu subscription
    assert reason.startswith("/joint_states is published as sensor_msgs/msg/JointState")
    assert reason.endswith("the mapping has sensor_msgs/msg/Imu")
    float32 = variant(tmp_path, "float32.yaml", ("std_msgs/msg/Float64", "std_msgs/msg/Float32"))
    reason, _ = start_mapping_error(float32, checkpoint, robot)  # Float32 commands may go out, to nobody
    assert robot.commands == []
    assert reason.startswith("/cmd is subscribed as std_msgs/msg/Float64")
    assert reason.endswith("the mapping has std_msgs/msg/Float32")


def test_the_node_process_exits_with_one_line_for_a_joint_typo(tmp_path, checkpoint):
    graph = Graph()
    try:
        robot = StreamingRobot(graph)
        robot.running = True
        typo = variant(tmp_path, "typo.yaml", ("position.pole", "position.polle"))
        proc = subprocess.Popen([sys.executable, "-m", "cq2l_ros.nodes.policy_node", "--ros-args", "-p",
                                 f"mapping_file:={typo}", "-p", f"checkpoint:={checkpoint}"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert graph.spin_until(lambda: proc.poll() is not None, 60)
        errors = [line for line in proc.stderr.read().splitlines() if "ERROR" in line]
        assert proc.returncode == 2 and len(errors) == 1, errors
        assert "does not fit the robot" in errors[0] and "no joint 'polle'" in errors[0]
        assert robot.commands == []
    finally:
        graph.close()


def test_a_misfit_found_later_sends_the_safe_command_and_raises_diagnostics_to_error(graph, checkpoint):
    node = policy_node(graph, checkpoint=checkpoint, diagnostics_period=0.1)
    robot = StreamingRobot(graph)
    reports = diagnostics(graph)
    wait_matched(graph, node, robot)
    robot.running = True
    assert graph.spin_until(lambda: node.commands >= 10, 10)
    # A publisher of another type appears on the observation topic.
    other = Graph()  # another participant (one cannot hold a topic under two types)
    imu_node = other.node("imu")
    imu = imu_node.create_publisher(Imu, "joint_states", 10)
    assert graph.spin_until(lambda: node.safe["mismatch"] >= 1, 5)
    assert graph.spin_until(lambda: reports[-1][0] == level(DiagnosticStatus.ERROR), 3)
    assert "published as sensor_msgs/msg/Imu" in reports[-1][1]
    commands = node.commands
    graph.spin_for(0.2)
    assert node.commands == commands and robot.commands[-1].data == 0.0  # every state answered safely
    imu_node.destroy_publisher(imu)  # gone: serving again
    other.close()
    assert graph.spin_until(lambda: node.commands > commands + 5 and reports[-1][0] == level(DiagnosticStatus.OK), 5)
    # A joint disappears from the messages.
    robot.names = ("cart",)
    mismatches = node.safe["mismatch"]
    assert graph.spin_until(lambda: node.safe["mismatch"] > mismatches + 3, 5)
    assert robot.commands[-1].data == 0.0
    assert graph.spin_until(lambda: reports[-1][0] == level(DiagnosticStatus.ERROR) and "pole" in reports[-1][1], 3)
    assert not node.done.done()  # after the start a misfit is a fault, not the end


def test_a_live_mapping_with_a_joint_typo_is_refused_and_the_old_one_keeps_serving(graph, tmp_path, checkpoint):
    node = policy_node(graph, checkpoint=checkpoint)
    robot = StreamingRobot(graph)
    client = ParamClient(graph, "policy_node")
    wait_matched(graph, node, robot)
    robot.running = True
    assert graph.spin_until(lambda: node.commands >= 10, 10)
    typo = variant(tmp_path, "typo.yaml", ("position.pole", "position.polle"))
    result = client.set(mapping_file=typo)
    assert result.successful  # the file itself is fine; the robot's messages lack the joint
    assert graph.spin_until(lambda: "polle" in node.mapping_refused, 5)
    assert graph.spin_until(lambda: client.get("mapping_file") == node.mapping.path, 5)  # set back
    commands = node.commands
    assert graph.spin_until(lambda: node.commands >= commands + 10, 5)  # the old mapping serves on
    assert node.mapping.path == MAPPING and node.safe["mismatch"] == 0 and node.inputs.skipped_total == 0
    # A good one takes over from the next message; no answer is lost on the way.
    doubled = variant(tmp_path, "doubled.yaml", ("{data: -1.0}", "{data: -2.0}"), ("{data: 1.0}", "{data: 2.0}"),
                      ("max_age: 0.1", "max_age: 0.1\n  sync: {slop: 0.03}"))  # new sync: new subscriptions
    before, published = len(robot.arrivals), len(robot.published)
    assert client.set(mapping_file=doubled).successful
    assert graph.spin_until(lambda: node.mapping.path == doubled and robot.commands[-1].data in (-2.0, 2.0), 5)
    graph.spin_for(0.3)
    # Answers came on as the states did (a loaded machine delays the robot's own ticks too).
    gaps = [b - a for (a, _), (b, _) in zip(robot.arrivals[before:], robot.arrivals[before + 1:])]
    ticks = [b - a for a, b in zip(robot.published[published:], robot.published[published + 1:])]
    assert max(gaps) < max(ticks) + MAX_AGE, (max(gaps), max(ticks))
    assert node.safe["mismatch"] == 0 and node.inputs.skipped_total == 0


def test_the_robot_applies_the_safe_command_when_the_policy_dies(graph, tmp_path, checkpoint):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    timeout = 0.2
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=100, rate_hz=50.0, command_timeout=timeout, startup_timeout=120.0)))

    def start_policy():
        return subprocess.Popen([sys.executable, "-m", "cq2l_ros.nodes.policy_node", "--ros-args", "-p",
                                 f"mapping_file:={MAPPING}", "-p", f"checkpoint:={checkpoint}"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    policy = start_policy()
    try:
        assert graph.spin_until(lambda: bridge.commands >= 50, 90)
        assert bridge.timeout_ticks == 0
        os.kill(policy.pid, signal.SIGKILL)
        policy.wait()
        killed = time.monotonic()
        assert graph.spin_until(lambda: bridge.timeout_ticks > 0, 5)
        # The first tick after command_timeout since the last command applied the safe command.
        assert time.monotonic() - bridge.command_at <= timeout + 2 / 50.0 + 0.05
        graph.spin_for(3.0 - (time.monotonic() - killed))
        ticks = bridge.timeout_ticks
        assert ticks >= (3.0 - timeout) * 50 * 0.8  # every tick of the silence, the safe command
        commands = bridge.commands
        policy = start_policy()  # restarted after 3 s
        restarted = time.monotonic()
        assert graph.spin_until(lambda: bridge.commands > commands + 5, 90)
        print(f"policy answering {time.monotonic() - restarted:.2f}s after its restart")
        after = bridge.timeout_ticks
        graph.spin_for(0.5)
        assert bridge.timeout_ticks == after  # commands again: no more timeout ticks
    finally:
        policy.kill()
        policy.wait()
