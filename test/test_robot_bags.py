"""Typed robot bags and transitions built from them through a mapping."""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from cq2l_ros.data.bags import BagError, read_bag
from cq2l_ros.robot.bags import TypedBagWriter, bag_topics, read_messages
from cq2l_ros.robot.mapping import MappingError, RobotMapping, jazzy_typestore, new_message
from cq2l_ros.robot.transitions import read_robot_bag

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # a real epoch time, as a robot's clock gives
EPISODES = (20, 15, 25)
NO_COMMAND, BEYOND, TWO_COMMANDS, NO_POLE, TERMINAL = 5, 8, 10, 12, 34

MAPPING = {
    "observation": {
        "inputs": [{"topic": "joint_states", "type": "sensor_msgs/msg/JointState",
                    "fields": ["position.cart", "velocity.cart", {"angle": "position.pole"}, "velocity.pole"]}],
    },
    "command": {"topic": "cmd", "type": "std_msgs/msg/Float64", "actions": [{"data": -1.0}, {"data": 1.0}],
                "tolerance": 0.5, "safe": {"data": 0.0}},
    "reward": "1.0 - abs(angle)",
    "done": "abs(next_angle) > 0.2",
    "episode": {"topic": "episode", "type": "std_msgs/msg/UInt32"},
}


def state(k):
    """The cart-pole state of global step k."""
    angle = 0.25 if k == TERMINAL else 0.001 * k
    return [0.01 * k, 0.1 + 0.001 * k, angle, -0.002 * k]


def joint_state(k, stamp):
    pos, vel, angle, rate = state(k)
    fields = {"header.stamp.sec": stamp // 1_000_000_000, "header.stamp.nanosec": stamp % 1_000_000_000}
    if k == NO_POLE:
        fields.update(name=["cart"], position=[pos], velocity=[vel])
    elif k % 2:  # drivers do not promise an order
        fields.update(name=["pole", "cart"], position=[angle, pos], velocity=[rate, vel])
    else:
        fields.update(name=["cart", "pole"], position=[pos, angle], velocity=[vel, rate])
    return new_message("sensor_msgs/msg/JointState", fields)


def write_robot_bag(path, storage="mcap", ns="", seed=0):
    """A robot at 50 Hz with +-2 ms jitter, its command 3-8 ms after each state, an episode counter."""
    rng = np.random.default_rng(seed)
    events = []
    k = 0
    for episode, length in enumerate(EPISODES):
        events.append((T0 + k * 20 * MS - 5 * MS, "episode", new_message("std_msgs/msg/UInt32", {"data": episode})))
        for _ in range(length):
            stamp = T0 + k * 20 * MS + int(rng.integers(-2 * MS, 2 * MS))
            events.append((stamp + 1 * MS, "joint_states", joint_state(k, stamp)))  # received 1 ms later
            delay = int(rng.integers(3 * MS, 8 * MS))
            value = (1.0 if k % 2 else -1.0) + float(rng.uniform(-0.1, 0.1))
            if k == BEYOND:
                value = 0.05
            if k not in (NO_COMMAND, NO_POLE):
                events.append((stamp + delay, "cmd", new_message("std_msgs/msg/Float64", {"data": value})))
            if k == TWO_COMMANDS:
                events.append((stamp + 12 * MS, "cmd", new_message("std_msgs/msg/Float64", {"data": -value})))
            k += 1
    events.sort(key=lambda e: e[0])
    with TypedBagWriter(path, storage, {"recorded_by": "test"}) as writer:
        writer.add_topic(f"{ns}/joint_states", "sensor_msgs/msg/JointState")
        writer.add_topic(f"{ns}/cmd", "std_msgs/msg/Float64")
        writer.add_topic(f"{ns}/episode", "std_msgs/msg/UInt32")
        for stamp, topic, msg in events:
            writer.write(f"{ns}/{topic}", stamp, msg)
    return path


@pytest.fixture(scope="module")
def robot_bag(tmp_path_factory):
    return write_robot_bag(tmp_path_factory.mktemp("robot") / "run")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_typed_bag_round_trip_in_time_order(tmp_path, storage):
    path = write_robot_bag(tmp_path / "run", storage)
    topics = bag_topics(path)
    assert topics.storage == storage and topics.metadata == {"recorded_by": "test"}
    assert topics.types == {"/joint_states": "sensor_msgs/msg/JointState", "/cmd": "std_msgs/msg/Float64",
                            "/episode": "std_msgs/msg/UInt32"}
    assert topics.counts == {"/joint_states": 60, "/cmd": 59, "/episode": 3}
    messages = list(read_messages(path, {"joint_states": "sensor_msgs/msg/JointState", "cmd": None}))
    assert len(messages) == 119 and {m.topic for m in messages} == {"joint_states", "cmd"}
    stamps = [m.stamp_ns for m in messages]
    assert stamps == sorted(stamps)
    first = messages[0].msg
    assert list(first.name) == ["cart", "pole"] and first.position.tolist() == [0.0, 0.0]
    every = list(read_messages(path))
    assert {m.topic for m in every} == {"/joint_states", "/cmd", "/episode"}


def test_connections_carry_the_jazzy_type_hash(tmp_path):
    path = write_robot_bag(tmp_path / "run")
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    hashes = {t["topic_metadata"]["type"]: t["topic_metadata"]["type_description_hash"]
              for t in info["topics_with_message_count"]}
    store = jazzy_typestore()
    assert hashes == {name: store.hash_rihs01(name) for name in hashes}
    assert hashes["sensor_msgs/msg/JointState"].startswith("RIHS01_")
    prefixes = [sys.prefix, *filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep))]
    shares = [Path(p) / "share" / "sensor_msgs" / "msg" / "JointState.json" for p in prefixes]
    share = next((p for p in shares if p.exists()), None)
    if share is None:
        pytest.skip("sensor_msgs is not installed")
    assert hashes["sensor_msgs/msg/JointState"] in share.read_text()  # the hash ros2 bag info would compute


def test_topic_resolution_and_bag_errors(tmp_path):
    path = write_robot_bag(tmp_path / "ns", ns="/robot1")
    names = {m.topic for m in read_messages(path, {"joint_states": None, "/robot1/cmd": None})}
    assert names == {"joint_states", "/robot1/cmd"}
    with pytest.raises(BagError, match=r"no topic 'odom' in the bag \(topics: /robot1/cmd"):
        list(read_messages(path, {"odom": None}))
    with pytest.raises(BagError, match="has type std_msgs/msg/Float64, the mapping expects geometry_msgs/msg/Twist"):
        list(read_messages(path, {"cmd": "geometry_msgs/msg/Twist"}))
    with pytest.raises(BagError, match="no topic '/cmd'"):
        list(read_messages(path, {"/cmd": None}))
    with TypedBagWriter(tmp_path / "two", "mcap") as writer:
        for ns in ("/a", "/b"):
            writer.add_topic(f"{ns}/cmd", "std_msgs/msg/Float64")
            writer.write(f"{ns}/cmd", 1, new_message("std_msgs/msg/Float64"))
        with pytest.raises(BagError, match="added twice"):
            writer.add_topic("/a/cmd", "std_msgs/msg/Float64")
        with pytest.raises(BagError, match="not in the ROS 2 Jazzy message set"):
            writer.add_topic("/c", "my_msgs/msg/Thing")
    with pytest.raises(BagError, match="'cmd' is ambiguous: /a/cmd, /b/cmd"):
        list(read_messages(tmp_path / "two", {"cmd": None}))
    with pytest.raises(BagError, match="no such bag"):
        list(read_messages(tmp_path / "missing"))


def test_robot_bag_becomes_the_expected_transitions(robot_bag):
    transitions, summary = read_robot_bag(robot_bag, RobotMapping.from_dict(MAPPING))
    assert summary.messages == {"joint_states": 60, "cmd": 59, "episode": 3}
    assert summary.skipped == {"joint_states: position.pole": 1}  # the message lacking the pole: counted, skipped
    assert summary.observations == 59 and summary.unsynchronised == 0
    # 58 pairs: 2 reset jumps, 1 beyond the tolerance; the one across the skipped message is a gap (kept).
    assert (summary.reset, summary.no_command, summary.beyond_tolerance, summary.gaps, summary.dropped) == (2, 0, 1, 1, 3)
    assert summary.commands == 59 and summary.commands_matched == 55 and summary.superseded == 1
    assert (summary.windows_without_command, summary.windows_with_several, summary.resets) == (1, 1, 2)
    assert summary.time_base == "header stamps" and summary.period_source == "estimated"
    assert summary.period_s == pytest.approx(0.02, abs=0.001) and summary.clock_offset_ms == 0.0  # one clock
    assert (summary.transitions, summary.terminated, summary.truncated, summary.episodes) == (55, 1, 1, 3)
    assert len(transitions) == 55 and transitions.obs_dim == 4
    assert [b - a for a, b in transitions.episode_bounds()] == [17, 14, 24]
    # Rows, exactly: the first, the pair across the skipped message, the truncated and the terminal ones.
    np.testing.assert_allclose(transitions.obs[0], state(0))
    np.testing.assert_allclose(transitions.next_obs[0], state(1))
    assert transitions.actions[:4].tolist() == [0, 1, 0, 1] and transitions.rewards[0] == 1.0
    starts = [row.tolist() for row in transitions.obs]
    across = starts.index(pytest.approx(state(NO_POLE - 1)))
    np.testing.assert_allclose(transitions.next_obs[across], state(NO_POLE + 1))
    assert transitions.actions[across] == (NO_POLE - 1) % 2  # the command held at the later tick
    assert transitions.rewards[across] == pytest.approx(1.0 - 0.011)
    truncated = int(np.flatnonzero(transitions.truncated)[0])
    np.testing.assert_allclose(transitions.next_obs[truncated], state(19))
    terminal = int(np.flatnonzero(transitions.terminated)[0])
    np.testing.assert_allclose(transitions.next_obs[terminal], state(TERMINAL))
    assert terminal + 1 == transitions.episode_bounds()[1][1]
    assert state(BEYOND) not in starts
    # Zero-order hold: a window without a command executes the one held (step NO_COMMAND - 1's) ...
    assert transitions.actions[starts.index(pytest.approx(state(NO_COMMAND)))] == (NO_COMMAND - 1) % 2
    # ... and of two commands before the next tick, the newer one is applied.
    assert transitions.actions[starts.index(pytest.approx(state(TWO_COMMANDS)))] == 1
    assert np.all(np.diff(summary.times_ns) > 0) and summary.times_ns[0] > 1_600_000_000 * 10**9


def test_without_an_episode_topic_done_alone_splits_episodes(robot_bag):
    mapping = dict(MAPPING)
    del mapping["episode"]
    transitions, summary = read_robot_bag(robot_bag, RobotMapping.from_dict(mapping))
    assert summary.reset == 1 and summary.transitions == 56 and summary.episodes == 2 and summary.truncated == 0
    assert "episode" not in summary.messages


def test_a_joint_in_no_message_is_a_mapping_error(robot_bag):
    mapping = copy.deepcopy(MAPPING)
    mapping["observation"]["inputs"][0]["fields"][2] = {"angle": "position.poll"}
    with pytest.raises(MappingError, match=r"^observation.inputs\[0\].fields\[2\]: 'position.poll' is in none of the 60"):
        read_robot_bag(robot_bag, RobotMapping.from_dict(mapping))


def test_two_inputs_synchronised_on_header_stamps(tmp_path):
    mapping = copy.deepcopy(MAPPING)
    del mapping["episode"], mapping["done"]
    mapping["observation"]["inputs"].append(
        {"topic": "imu", "type": "sensor_msgs/msg/Imu", "fields": ["angular_velocity.z"]})
    mapping["observation"]["sync"] = {"slop": 0.004, "queue_size": 10}
    rng = np.random.default_rng(1)
    with TypedBagWriter(tmp_path / "two", "mcap") as writer:
        writer.add_topic("joint_states", "sensor_msgs/msg/JointState")
        writer.add_topic("imu", "sensor_msgs/msg/Imu")
        writer.add_topic("cmd", "std_msgs/msg/Float64")
        events = []
        for k in range(40):  # the IMU at 100 Hz, the joints at 50 Hz; the IMU arrives up to 15 ms late
            t = T0 + k * 10 * MS
            imu = new_message("sensor_msgs/msg/Imu", {"angular_velocity.z": float(k),
                                                      "header.stamp.sec": t // 10**9, "header.stamp.nanosec": t % 10**9})
            events.append((t + int(rng.integers(0, 15 * MS)), "imu", imu))
            if k % 2 == 0:
                js_stamp = t + int(rng.integers(-1 * MS, 1 * MS))
                events.append((js_stamp + 1 * MS, "joint_states", joint_state(20 + k // 2, js_stamp)))
                events.append((t + 16 * MS, "cmd", new_message("std_msgs/msg/Float64", {"data": 1.0})))
        for stamp, topic, msg in sorted(events, key=lambda e: e[0]):
            writer.write(topic, stamp, msg)
    transitions, summary = read_robot_bag(tmp_path / "two", RobotMapping.from_dict(mapping))
    assert summary.observations == 20 and summary.unsynchronised == 20  # every odd IMU message is left over
    assert transitions.obs[:, 4].tolist() == [float(2 * i) for i in range(len(transitions))]
    np.testing.assert_allclose(transitions.obs[:, :4], [state(20 + i) for i in range(len(transitions))])
    assert len(transitions) == 19


def test_unstamped_headers_synchronise_on_bag_times(tmp_path):
    mapping = copy.deepcopy(MAPPING)
    del mapping["episode"], mapping["done"]
    mapping["observation"]["inputs"].append({"topic": "imu", "type": "sensor_msgs/msg/Imu", "fields": ["linear_acceleration.x"]})
    mapping["observation"]["sync"] = {"slop": 0.005}
    with TypedBagWriter(tmp_path / "unstamped", "mcap") as writer:
        for topic, type_name in (("joint_states", "sensor_msgs/msg/JointState"), ("imu", "sensor_msgs/msg/Imu"),
                                 ("cmd", "std_msgs/msg/Float64")):
            writer.add_topic(topic, type_name)
        for k in range(20, 30):
            t = T0 + k * 20 * MS
            writer.write("joint_states", t, joint_state(k, 0))  # a driver that never sets the stamp
            writer.write("imu", t + 2 * MS, new_message("sensor_msgs/msg/Imu", {"linear_acceleration.x": float(k)}))
            writer.write("cmd", t + 5 * MS, new_message("std_msgs/msg/Float64", {"data": -1.0}))
            writer.write("imu", t + 12 * MS, new_message("sensor_msgs/msg/Imu", {"linear_acceleration.x": -1.0}))
    transitions, summary = read_robot_bag(tmp_path / "unstamped", RobotMapping.from_dict(mapping))
    assert summary.observations == 10 and len(transitions) == 9 and summary.unsynchronised == 10
    assert transitions.obs[:, 4].tolist() == [float(k) for k in range(20, 29)]


def test_cli_writes_a_transitions_bag_with_task_and_provenance(robot_bag, tmp_path, capsys):
    from cq2l_ros.robot.cli import add_parser

    mapping_file = tmp_path / "robot.yaml"
    mapping_file.write_text(yaml.safe_dump(MAPPING))
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "transitions"
    args = parser.parse_args(["robot-transitions", str(robot_bag), "--mapping", str(mapping_file), "-o", str(out),
                              "--json"])
    assert args.func(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["transitions"] == 55 and printed["dropped"] == 3 and printed["skipped_total"] == 1
    assert printed["windows_without_command"] == 1 and printed["resets"] == 2
    contents = read_bag(out, n_actions=2)
    expected, _ = read_robot_bag(robot_bag, RobotMapping.from_dict(MAPPING))
    np.testing.assert_allclose(contents.transitions.to_rows(), expected.to_rows())
    meta = contents.metadata
    assert (meta["obs_dim"], meta["n_actions"], meta["task"]["obs_dim"], meta["task"]["n_actions"]) == (4, 2, 4, 2)
    assert meta["mapping"] == MAPPING and meta["mapping_file"] == str(mapping_file)
    assert meta["source_bag"] == str(robot_bag) and meta["robot_summary"]["transitions"] == 55
    assert meta["episodes"] == 3 and meta["collection_start_ns"] > T0
    preset_out = tmp_path / "preset"
    args = parser.parse_args(["robot-transitions", str(robot_bag), "--mapping", str(mapping_file), "-o", str(preset_out),
                              "--env", "CartPole-v0", "--storage", "sqlite3"])
    assert args.func(args) == 0
    preset_meta = read_bag(preset_out).metadata
    assert preset_meta["env_id"] == "CartPole-v0" and preset_meta["task"]["name"] == "CartPole-v0"
    from cq2l_ros.cli import CliError

    args = parser.parse_args(["robot-transitions", str(robot_bag), "--mapping", str(tmp_path / "none.yaml"),
                              "-o", str(tmp_path / "x")])
    with pytest.raises(CliError, match="none.yaml: cannot read"):
        args.func(args)
    with pytest.raises(CliError, match="exists already"):
        args.func(parser.parse_args(["robot-transitions", str(robot_bag), "--mapping", str(mapping_file), "-o", str(out)]))
