"""bag_recorder_node recording typed robot topics (``topics``) into a bag rosbags reads back, and
the task in the bag metadata (the recorder's and ``cq2l collect``'s, one schema).
"""

from __future__ import annotations

from dataclasses import replace

from cq2l_ros.task import preset


def test_train_reads_a_robot_bag_through_the_mapping(tmp_path, capsys):
    import json

    import yaml
    from test_robot_bags import MAPPING, write_robot_bag

    from cq2l_ros.checkpoint import Checkpoint
    from cq2l_ros.cli import main
    from cq2l_ros.robot.transitions import read_robot_bag
    from cq2l_ros.task import task_for

    bag = write_robot_bag(tmp_path / "robot")  # a foreign bag: no task in its metadata
    mapping = tmp_path / "mapping.yaml"
    mapping.write_text(yaml.safe_dump(MAPPING))
    transitions, counts = read_robot_bag(bag, mapping)
    run = ["train", str(bag), "--mapping", str(mapping), "--steps", "3", "--eval-every", "0", "--select", "none",
           "--quiet", "--json", "--out"]
    assert main([*run, str(tmp_path / "run")]) == 0
    out, err = capsys.readouterr()
    assert f"{bag}: {counts.line()}" in err  # the mapping's counts, printed
    summary = json.loads(out)
    assert summary["env_id"] == "task" and f"{len(transitions)} transitions" in summary["dataset"]
    trained = Checkpoint.load(tmp_path / "run" / "checkpoint.json")
    assert replace(trained.task, input_scale=None) == task_for(4, 2)  # derived from the mapping
    assert trained.task.input_scale is not None  # a robot task: scaled from the data
    # The task flags come first; one that does not fit the mapping is a one-line error.
    assert main([*run, str(tmp_path / "five"), "--obs-dim", "5", "--n-actions", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "5 inputs and 2 actions" in err and "4 and 2" in err and "\n" not in err, err


def test_collection_metadata_names_the_task():
    from cq2l_ros.behavior import collect

    made = collect("MountainCar-v0", 20, "random", seed=0)
    assert made.metadata["task"] == preset("MountainCar-v0").to_dict()


# ---- typed topics over real DDS -----------------------------------------------------------------

import pytest  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosutil import Graph  # noqa: E402

SIM_START_NS = 1000 * 10**9  # a sim time far from the wall clock's



def recorder(graph: Graph, **values):
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode

    overrides = [Parameter(k, value=v) for k, v in values.items()]
    return graph.add(BagRecorderNode(context=graph.context, parameter_overrides=overrides))


def test_recorder_writes_typed_topics_rosbags_reads_back_stamped_by_the_node_clock(graph, tmp_path):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, UInt32

    from cq2l_ros.robot.bags import bag_topics, read_messages
    from cq2l_ros.task import task_for

    robot = graph.node("robot")
    clock_pub = robot.create_publisher(Clock, "/clock", 10)
    sim_ns = [SIM_START_NS]

    def tick(step_ns: int = 10**6) -> None:
        sim_ns[0] += step_ns
        clock_pub.publish(Clock(clock=rclpy_time(sim_ns[0])))

    joints = robot.create_publisher(JointState, "joint_states", QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    cmd = robot.create_publisher(Float64, "cmd", 10)
    node = recorder(graph, output=str(tmp_path / "bag"), topics=["joint_states", "cmd:std_msgs/msg/Float64", "episode"],
                    obs_dim=4, n_actions=2, use_sim_time=True)
    assert graph.spin_until(lambda: (tick(), node.get_clock().now().nanoseconds > SIM_START_NS)[1])
    episode = robot.create_publisher(UInt32, "episode", QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    episode.publish(UInt32(data=7))  # most likely before the recorder subscribes: latched, so recorded anyway
    assert graph.spin_until(lambda: len(node.subscribed) == 3 and joints.get_subscription_count() == 1
                            and cmd.get_subscription_count() == 1 and node.counts.get("/episode") == 1)
    # QoS matched to the publishers: best effort for the sensor, latched for the episode.
    assert node.subscribed["/joint_states"].reliability == ReliabilityPolicy.BEST_EFFORT
    assert node.subscribed["/cmd"].reliability == ReliabilityPolicy.RELIABLE
    assert node.subscribed["/episode"].durability == DurabilityPolicy.TRANSIENT_LOCAL
    for i in range(5):
        joints.publish(JointState(name=["cart", "pole"], position=[0.1 * i, 0.0], velocity=[0.0, 0.0]))
        # Best effort may drop a sample; each is waited for, so the counts below are exact.
        assert graph.spin_until(lambda n=i: node.counts.get("/joint_states", 0) > n, 5)
        if i < 3:
            cmd.publish(Float64(data=float(i)))
            assert graph.spin_until(lambda n=i: node.counts.get("/cmd", 0) > n, 5)
        tick()
    end_ns = sim_ns[0]
    node.on_shutdown()

    topics = bag_topics(tmp_path / "bag")
    assert topics.types == {"/joint_states": "sensor_msgs/msg/JointState", "/cmd": "std_msgs/msg/Float64",
                            "/episode": "std_msgs/msg/UInt32"}
    assert topics.counts == {"/joint_states": 5, "/cmd": 3, "/episode": 1}
    assert topics.metadata["task"] == task_for(4, 2).to_dict()
    messages = list(read_messages(tmp_path / "bag"))
    stamps = [m.stamp_ns for m in messages]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert SIM_START_NS < stamps[0] and stamps[-1] <= end_ns + 10**6  # sim time, not the wall clock's
    assert [m.msg.data for m in messages if m.topic == "/cmd"] == [0.0, 1.0, 2.0]
    assert [m.msg.position[0] for m in messages if m.topic == "/joint_states"] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert [m.msg.data for m in messages if m.topic == "/episode"] == [7]


def rclpy_time(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=ns // 10**9, nanosec=ns % 10**9)


@pytest.mark.parametrize("entry, reason", [
    ("", "empty"),
    ("cmd:std_msgs/msg/Float64:x", "name or name:pkg/msg/Type"),
    ("cmd:Float64", "package/msg/Type"),
    ("cmd:std_msgs/msg/Nope", "not installed"),
    ("bad name", "topic name"),
])
def test_a_malformed_topics_entry_is_a_one_line_error_at_start(graph, tmp_path, entry, reason):
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode

    with pytest.raises(ValueError, match=r"^parameter topics: ") as info:
        BagRecorderNode(context=graph.context, parameter_overrides=[
            Parameter("output", value=str(tmp_path / "bag")), Parameter("topics", value=["joint_states", entry])])
    assert reason in str(info.value) and "\n" not in str(info.value)


def test_the_recorder_command_reports_a_bad_entry_or_task_in_one_line(tmp_path, capsys):
    from cq2l_ros.nodes.bag_recorder_node import main

    for values, reason in ((["topics:=[cmd, /cmd]"], "twice"), (["n_actions:=3"], "obs_dim")):
        args = ["bag_recorder_node", "--ros-args", "-p", f"output:={tmp_path / 'bag'}"]
        for value in values:
            args += ["-p", value]
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: parameter ") and reason in err and "\n" not in err, err
    assert not (tmp_path / "bag").exists()


def test_a_topic_of_another_type_than_given_stops_the_recorder(graph, tmp_path):
    from std_msgs.msg import Float64

    publisher = graph.node("robot").create_publisher(Float64, "cmd", 10)
    node = recorder(graph, output=str(tmp_path / "bag"), topics=["cmd:std_msgs/msg/UInt32"])
    assert graph.spin_until(lambda: node.done.done(), 5)
    assert node.exit_code == 2 and not node.subscribed and publisher.get_subscription_count() == 0


def test_transitions_recording_writes_the_task_of_a_task_file(graph, tmp_path):
    import numpy as np
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float32MultiArray

    from cq2l_ros.data.bags import read_bag
    from cq2l_ros.data.codec import serialize_float32_multiarray_cdr
    from cq2l_ros.nodes.common import TRANSITIONS_QOS, TRANSITIONS_TOPIC
    from cq2l_ros.task import TaskSpec

    task_file = tmp_path / "task.yaml"
    task_file.write_text("name: arm\nobs_dim: 7\nn_actions: 5\n")
    node = recorder(graph, output=str(tmp_path / "bag"), task_file=str(task_file))
    publisher = graph.node("sender").create_publisher(Float32MultiArray, TRANSITIONS_TOPIC, TRANSITIONS_QOS)
    assert graph.spin_until(lambda: publisher.get_subscription_count() == 1)
    rows = np.zeros((3, 2 * 7 + 4), dtype=np.float32)
    rows[:, 7] = [0, 4, 2]  # actions
    publisher.publish(deserialize_message(serialize_float32_multiarray_cdr(rows), Float32MultiArray))
    assert graph.spin_until(lambda: node.writer is not None and node.writer.rows == 3)
    node.on_shutdown()
    contents = read_bag(tmp_path / "bag")
    assert TaskSpec.from_dict(contents.metadata["task"]) == TaskSpec.from_yaml(task_file)
    assert contents.metadata["obs_dim"] == 7 and contents.metadata["n_actions"] == 5 and len(contents.transitions) == 3


def test_a_busy_recorder_stamps_messages_when_they_reached_it_in_order(graph, tmp_path):
    """Callbacks that run late (the recorder busy) still log when each message came, in stamp order."""
    import time

    from std_msgs.msg import Float64, UInt32

    from cq2l_ros.robot.bags import read_messages

    robot = graph.node("robot_late")
    cmd = robot.create_publisher(Float64, "cmd", 10)
    count = robot.create_publisher(UInt32, "tick", 10)
    node = recorder(graph, output=str(tmp_path / "bag"), topics=["cmd:std_msgs/msg/Float64", "tick:std_msgs/msg/UInt32"])
    assert graph.spin_until(lambda: len(node.subscribed) == 2 and cmd.get_subscription_count() == 1
                            and count.get_subscription_count() == 1)
    sent = []
    for i in range(6):  # not spun meanwhile: every callback runs after the last publication
        (cmd if i % 2 else count).publish(Float64(data=float(i)) if i % 2 else UInt32(data=i))
        sent.append(time.time_ns())
        time.sleep(0.03)
    time.sleep(0.2)
    assert graph.spin_until(lambda: sum(node.counts.values()) == 6, 5)
    node.on_shutdown()
    messages = list(read_messages(tmp_path / "bag"))
    assert [int(m.msg.data) for m in messages] == list(range(6))  # the order they came in, across topics
    for message, at in zip(messages, sent):
        assert abs(message.stamp_ns - at) < 15_000_000  # when it came, not when the callback ran (0.2 s on)
