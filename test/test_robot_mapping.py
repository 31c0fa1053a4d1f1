"""The robot mapping: validation against the Jazzy message set, observations, the action table."""

from __future__ import annotations

import copy
import textwrap

import numpy as np
import pytest
import yaml

import cq2l_ros.robot.mapping as mapping_module
from cq2l_ros.robot.mapping import MappingError, RobotMapping, SkipMessage, fill_message, new_message, stamp_ns


def docstring_block(doc: str, index: int = 0) -> str:
    """The ``index``-th literal block of ``doc`` (the indented lines after a ``::``), dedented."""
    lines = doc.split("::")[index + 1].split("\n")[1:]
    end = next((i for i, line in enumerate(lines) if line and not line.startswith(" ")), len(lines))
    return textwrap.dedent("\n".join(lines[:end])).strip() + "\n"


def docstring_example(doc: str, index: int = 0) -> dict:
    """The ``index``-th literal block of ``doc``, as YAML."""
    return yaml.safe_load(docstring_block(doc, index))


EXAMPLE = docstring_example(mapping_module.__doc__)
RIG_EXAMPLE = docstring_example(mapping_module.__doc__, 1)

MULTI = {
    "observation": {
        "inputs": [
            {"topic": "joint_states", "type": "sensor_msgs/msg/JointState",
             "fields": ["position.cart", {"angle": "position.pole"}, "effort.cart"]},
            {"topic": "odom", "type": "nav_msgs/msg/Odometry", "fields": ["pose.pose.position.x", "twist.twist.angular.z"]},
            {"topic": "imu", "type": "sensor_msgs/Imu", "fields": ["angular_velocity.z", "orientation_covariance[4]"]},
            {"topic": "pose", "type": "geometry_msgs/msg/PoseStamped", "fields": ["pose.orientation.w"]},
            {"topic": "vel", "type": "geometry_msgs/msg/TwistStamped", "fields": ["twist.linear.y"]},
            {"topic": "level", "type": "std_msgs/msg/Float32", "fields": ["data"]},
            {"topic": "array", "type": "std_msgs/msg/Float64MultiArray", "fields": ["data[2]", "data[0]"]},
        ],
        "sync": {"slop": 0.03, "queue_size": 5},
    },
    "command": {"topic": "cmd_vel", "type": "geometry_msgs/msg/Twist",
                "actions": [{"linear.x": 0.5}, {"angular.z": 1.0}, {"angular.z": -1.0}, {}]},
    "reward": "-abs(angle) - 0.1 * abs(nx3)",
    "done": "abs(next_angle) > 0.5",
}


def multi_messages():
    return {
        "joint_states": new_message("sensor_msgs/msg/JointState", {
            "name": ["pole", "cart"], "position": [0.2, 1.5], "velocity": [], "effort": [0.0, -3.0]}),
        "odom": new_message("nav_msgs/msg/Odometry", {"pose.pose.position.x": 4.0, "twist.twist.angular.z": -0.5}),
        "imu": new_message("sensor_msgs/msg/Imu", {"angular_velocity.z": 0.25,
                                                   "orientation_covariance": [0, 0, 0, 0, 7.0, 0, 0, 0, 0]}),
        "pose": new_message("geometry_msgs/msg/PoseStamped", {"pose.orientation.w": 1.0}),
        "vel": new_message("geometry_msgs/msg/TwistStamped", {"twist.linear.y": 0.125}),
        "level": new_message("std_msgs/msg/Float32", {"data": 9.5}),
        "array": new_message("std_msgs/msg/Float64MultiArray", {"data": [10.0, 11.0, 12.0]}),
    }


def test_docstring_example_is_a_valid_mapping():
    mapping = RobotMapping.from_dict(EXAMPLE)
    assert (mapping.obs_dim, mapping.n_actions) == (4, 2)
    assert [x.topic for x in mapping.inputs] == ["joint_states"] and mapping.inputs[0].type_name.endswith("JointState")
    assert (mapping.sync.slop, mapping.sync.queue_size, mapping.max_age) == (0.02, 10, 0.1)
    assert mapping.command_fields(1) == {"data": 1.0} and mapping.safe_fields() == {"data": 0.0}
    assert mapping.episode.topic == "episode" and mapping.sync_on_headers


def test_docstring_example_of_a_driver_with_its_own_reward_and_episode_topics_is_a_valid_mapping():
    mapping = RobotMapping.from_dict(RIG_EXAMPLE)
    assert (mapping.obs_dim, mapping.n_actions) == (4, 2)
    assert mapping.command_fields(0) == {"data": -10.0}
    assert mapping.episode.topic == "/rig/finished"


def test_every_supported_type_maps_to_the_observation():
    mapping = RobotMapping.from_dict(MULTI)
    assert mapping.obs_dim == 12 and mapping.n_actions == 4
    assert mapping.inputs[2].type_name == "sensor_msgs/msg/Imu"  # pkg/Name is accepted
    obs = mapping.observation(multi_messages())
    assert obs.dtype == np.float64
    assert obs.tolist() == [1.5, 0.2, -3.0, 4.0, -0.5, 0.25, 7.0, 1.0, 0.125, 9.5, 12.0, 10.0]
    assert not mapping.sync_on_headers  # Float32 and the arrays have no header


def test_named_fields_in_expressions():
    mapping = RobotMapping.from_dict(MULTI)
    obs = np.array([[0.0, 0.3] + [0.0] * 10, [0.0, -0.7, 0.0, 2.0] + [0.0] * 8])
    env = mapping.expression_env(obs[:1].repeat(2, 0), obs)
    assert mapping.reward.evaluate(env, 2).tolist() == pytest.approx([-0.3, -0.3 - 0.2])
    assert mapping.done.evaluate_bool(env, 2).tolist() == [False, True]
    assert "angle" in mapping.expression_names() and "next_angle" in mapping.expression_names()


def test_message_lacking_a_joint_is_a_skip():
    mapping = RobotMapping.from_dict(EXAMPLE)
    without_pole = new_message("sensor_msgs/msg/JointState", {"name": ["cart"], "position": [1.0], "velocity": [0.0]})
    with pytest.raises(SkipMessage, match="no joint 'pole'") as info:
        mapping.observation({"joint_states": without_pole})
    assert info.value.key == ("joint_states", "position.pole")
    no_velocity = new_message("sensor_msgs/msg/JointState", {"name": ["cart", "pole"], "position": [1.0, 0.1]})
    with pytest.raises(SkipMessage, match="no velocity for joint 'cart'"):
        mapping.observation({"joint_states": no_velocity})
    short = RobotMapping.from_dict(MULTI).inputs[6]
    with pytest.raises(SkipMessage, match=r"data\[2\]: the message has 2 elements"):
        short.values(new_message("std_msgs/msg/Float64MultiArray", {"data": [1.0, 2.0]}))


def _with(path, value):
    obj = copy.deepcopy(MULTI)
    target = obj
    *parents, leaf = path
    for key in parents:
        target = target[key]
    if value is KeyError:
        del target[leaf]
    else:
        target[leaf] = value
    return obj


IN0 = ("observation", "inputs", 0)
BAD = [
    # (change, the message must start with, and contain)
    ((*IN0, "type"), "sensor_msgs/msg/JointStat", "observation.inputs[0].type:", "unknown message type"),
    ((*IN0, "type"), "not a type", "observation.inputs[0].type:", "unknown message type"),
    ((*IN0, "fields"), ["positon.cart"], "observation.inputs[0].fields[0]:", "unknown field 'positon'"),
    ((*IN0, "fields"), ["position"], "observation.inputs[0].fields[0]:", "needs a joint name"),
    ((*IN0, "fields"), ["header.frame_id"], "observation.inputs[0].fields[0]:", "type mismatch"),
    ((*IN0, "fields"), ["header.stamp"], "observation.inputs[0].fields[0]:", "type mismatch"),
    ((*IN0, "fields"), ["name[0]"], "observation.inputs[0].fields[0]:", "type mismatch"),
    ((*IN0, "fields"), [], "observation.inputs[0].fields:", "non-empty"),
    ((*IN0, "fields"), [{"x3": "position.cart"}], "observation.inputs[0].fields[0]:", "cannot name a field"),
    ((*IN0, "fields"), [{"a": "position.cart", "b": "position.pole"}], "observation.inputs[0].fields[0]:", "one 'NAME"),
    ((*IN0, "topic"), KeyError, "observation.inputs[0].topic:", "missing key"),
    ((*IN0, "topc"), "x", "observation.inputs[0].topc:", "unknown key"),
    (("observation", "inputs", 1, "fields"), ["pose.pose.position"], "observation.inputs[1].fields[0]:",
     "is a geometry_msgs/msg/Point message, not a number (name one of its fields: x, y, z)"),
    (("observation", "inputs", 1, "fields"), ["pose.covariance"], "observation.inputs[1].fields[0]:", "an array"),
    (("observation", "inputs", 1, "fields"), ["pose.pose.position.x.y"], "observation.inputs[1].fields[0]:",
     "has no field 'y'"),
    (("observation", "inputs", 2, "fields"), ["orientation_covariance[9]"], "observation.inputs[2].fields[0]:",
     "out of range"),
    (("observation", "inputs", 2, "fields"), ["angular_velocity[0]"], "observation.inputs[2].fields[0]:", "not an array"),
    (("observation", "inputs", 6, "fields"), ["data"], "observation.inputs[6].fields[0]:", "pick one element"),
    (("observation", "inputs", 1, "topic"), "joint_states", "observation.inputs[1].topic:", "mapped twice"),
    (("observation", "inputs"), [], "observation.inputs:", "non-empty"),
    (("observation", "sync", "slop"), 0, "observation.sync.slop:", "must be > 0"),
    (("observation", "sync", "queue_size"), 2.5, "observation.sync.queue_size:", "integer"),
    (("observation", "max_age"), "soon", "observation.max_age:", "finite number"),
    (("command",), KeyError, "command:", "missing key"),
    (("command", "type"), KeyError, "command.type:", "missing key"),
    (("command", "type"), "geometry_msgs/msg/Twst", "command.type:", "unknown message type"),
    (("command", "actions"), [], "command.actions:", "non-empty"),
    (("command", "actions"), [{"linear.w": 1.0}], "command.actions[0].linear.w:", "unknown field 'w'"),
    (("command", "actions"), [{"linear.x": "fast"}], "command.actions[0].linear.x:", "finite number"),
    (("command", "actions"), [{"linear": 1.0}], "command.actions[0].linear:", "type mismatch"),
    (("command", "actions"), [{"linear.x": 1.0}, {"linear.x": 1.0}], "command.actions[1]:", "the same command"),
    (("command", "tolerance"), -1, "command.tolerance:", ">= 0"),
    (("command", "safe"), {"angular.q": 0}, "command.safe.angular.q:", "unknown field"),
    (("command", "topic"), "odom", "command.topic:", "observation input too"),
    (("reward",), KeyError, "reward:", "missing key"),
    (("reward",), "angel * 2", "reward:", "unknown name 'angel'"),
    (("done",), "import os", "done:", "cannot parse"),
    (("episode",), {"topic": "episode", "type": "std_msgs/msg/String"}, "episode.type:", "type mismatch"),
    (("episode",), {"topic": "episode"}, "episode.type:", "missing key"),
    (("rewrd",), "1", "rewrd:", "unknown key"),
]


@pytest.mark.parametrize(("path", "value", "start", "contains"), BAD, ids=[f"{b[2]}{b[3]}" for b in BAD])
def test_bad_mapping_is_a_one_line_error_naming_the_key(path, value, start, contains):
    with pytest.raises(MappingError) as info:
        RobotMapping.from_dict(_with(path, value))
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(start), message
    assert contains in message, message


def test_command_value_types():
    base = {**EXAMPLE, "command": {"topic": "cmd", "type": "std_msgs/msg/Float64MultiArray",
                                   "actions": [{"data": [1.0, 0.0]}, {"data": [0.0, 1.0]}]}}
    mapping = RobotMapping.from_dict(base)
    assert mapping.nearest_action(new_message("std_msgs/msg/Float64MultiArray", {"data": [0.1, 0.8]})) == 1
    assert mapping.nearest_action(new_message("std_msgs/msg/Float64MultiArray", {"data": [0.1]})) is None  # wrong length
    for actions, contains in (
        ([{"data": 1.0}], "is an array of numbers"),
        ([{"data": [1.0]}, {"data": [1.0, 2.0]}], "different lengths"),
        ([{"data[0]": 1.0}], "set a whole array"),
    ):
        with pytest.raises(MappingError, match=contains):
            RobotMapping.from_dict({**base, "command": {**base["command"], "actions": actions}})
    stamped = {**EXAMPLE, "command": {"topic": "cmd", "type": "geometry_msgs/msg/TwistStamped",
                                      "actions": [{"twist.linear.x": 1.0, "header.frame_id": "base"}]}}
    assert RobotMapping.from_dict(stamped).command_fields(0)["header.frame_id"] == "base"
    with pytest.raises(MappingError, match="header.frame_id: type mismatch"):
        RobotMapping.from_dict({**stamped, "command": {**stamped["command"], "actions": [{"header.frame_id": 3}]}})
    with pytest.raises(MappingError, match="type mismatch: 'data' is uint32"):
        RobotMapping.from_dict({**EXAMPLE, "command": {"topic": "c", "type": "std_msgs/msg/UInt32",
                                                       "actions": [{"data": 1.5}]}})


def test_nearest_action_and_default_tolerance():
    mapping = RobotMapping.from_dict(MULTI)  # Twist table: (x, z) = (0.5, 0), (0, 1), (0, -1), (0, 0)
    assert mapping.command.tolerance == pytest.approx(0.25)  # half the smallest gap (0.5 between 0 and 3)
    twist = new_message("geometry_msgs/msg/Twist", {"angular.z": 0.9})
    assert mapping.nearest_action(twist) == 1
    assert mapping.nearest_action(new_message("geometry_msgs/msg/Twist", {"linear.x": 0.4})) == 0
    assert mapping.nearest_action(new_message("geometry_msgs/msg/Twist", {"angular.z": 0.5})) is None
    assert mapping.nearest_action(new_message("geometry_msgs/msg/Twist", {"linear.y": 5.0})) == 3  # y is not matched
    example = RobotMapping.from_dict(EXAMPLE)  # tolerance 0.5 around -1 and +1
    assert [example.nearest_action(new_message("std_msgs/msg/Float64", {"data": v})) for v in
            (-1.4, -0.6, -0.4, 0.0, 0.5, 1.2, float("nan"))] == [0, 0, None, None, 1, 1, None]
    with pytest.raises(IndexError):
        example.command_fields(2)


def test_from_yaml_names_the_file(tmp_path):
    good = tmp_path / "robot.yaml"
    good.write_text(yaml.safe_dump(EXAMPLE))
    assert RobotMapping.from_yaml(good).path == str(good)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**EXAMPLE, "reward": "x9"}))
    with pytest.raises(MappingError, match=rf"^{bad}: reward: .*unknown name 'x9'"):
        RobotMapping.from_yaml(bad)
    broken = tmp_path / "broken.yaml"
    broken.write_text("observation: [\n")
    with pytest.raises(MappingError, match=r"not valid YAML at line 2"):  # the format of every YAML file
        RobotMapping.from_yaml(broken)
    with pytest.raises(MappingError, match="cannot read"):
        RobotMapping.from_yaml(tmp_path / "missing.yaml")
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(MappingError, match="must be a mapping"):
        RobotMapping.from_yaml(empty)


def test_fill_message_and_stamp_on_rosbags_and_rclpy_messages():
    msg = fill_message(new_message("geometry_msgs/msg/TwistStamped"), {"twist.linear.x": 2, "header.stamp.sec": 3})
    assert msg.twist.linear.x == 2.0 and isinstance(msg.twist.linear.x, float)
    msg.header.stamp.nanosec = 5
    assert stamp_ns(msg) == 3_000_000_005
    assert stamp_ns(new_message("std_msgs/msg/Float64")) is None
    rclpy_msgs = pytest.importorskip("geometry_msgs.msg")
    live = fill_message(rclpy_msgs.TwistStamped(), {"twist.angular.z": 1, "header.frame_id": "base"})
    assert live.twist.angular.z == 1.0 and live.header.frame_id == "base"
    std_msgs = pytest.importorskip("std_msgs.msg")
    assert list(fill_message(std_msgs.Float64MultiArray(), {"data": [1, 2]}).data) == [1.0, 2.0]
    assert fill_message(std_msgs.Int32(), {"data": 3.0}).data == 3
