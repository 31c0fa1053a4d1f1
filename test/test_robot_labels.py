"""Action labels, rewards and episode ends of a robot log, against what a driver nobody here wrote did.

The driver (test/rig_driver.py) holds each force until the next (zero-order hold), publishes a
reward and an episode-end flag with every step and never the state it failed in; its log is
synthesised with delivery latencies, jitter and late answers of a busy controller.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from rig_driver import MAPPING, key, synthesize_log, wrong_labels

from cq2l_ros.robot.mapping import MappingError, RobotMapping, new_message
from cq2l_ros.robot.transitions import build_transitions


def crossing(transitions, log) -> int:
    """Transitions from one episode's state to another's (an unflagged reset jump)."""
    return sum(1 for o, n in zip(transitions.obs, transitions.next_obs)
               if log.episode_of[key(o)] != log.episode_of[key(n)])


@pytest.mark.parametrize("rate_hz", [50.0, 200.0])
def test_labels_are_what_the_driver_applied_under_latency_jitter(rate_hz):
    log = synthesize_log(rate_hz, 40, seed=3)
    transitions, summary = build_transitions(log.messages, RobotMapping.from_dict(MAPPING))
    wrong, compared = wrong_labels(transitions, log.truth)
    assert compared == len(transitions) > 3000
    assert wrong <= 0.005 * compared, summary.ambiguity_line()
    # Late answers make windows with no command and with two: reported, and still labelled right.
    assert summary.windows_without_command > 50 and summary.windows_with_several > 50
    assert summary.time_base == "header stamps" and summary.period_s == pytest.approx(1 / rate_hz, rel=0.01)
    # Every reset jump flagged, none a transition; terminals are the driver's failures.
    assert summary.resets == 40 and crossing(transitions, log) == 0
    assert (summary.terminated, summary.truncated) == (log.failures, log.truncations)
    assert log.failures >= 10 and log.truncations >= 1
    # The returns the robot's own reward and end topics report, episode by episode.
    np.testing.assert_allclose(transitions.episode_returns(), log.returns)
    assert summary.unobserved_next == 40 and summary.no_reward == 0


@pytest.mark.parametrize("source", ["echo", "effort"])
def test_the_applied_command_is_preferred_when_the_robot_reports_it(source):
    log = synthesize_log(200.0, 20, seed=4, echo=source == "echo", effort=source == "effort")
    mapping = copy.deepcopy(MAPPING)
    mapping["command"]["applied"] = ({"topic": "/rig/applied", "type": "std_msgs/msg/Float64"} if source == "echo"
                                     else {"topic": "/rig/state", "type": "sensor_msgs/msg/JointState",
                                           "field": "effort.trolley"})
    transitions, summary = build_transitions(log.messages, RobotMapping.from_dict(mapping))
    # The failed state (and its effort) was never published: those steps fall back to the command topic.
    assert summary.labels_from == "applied" and summary.applied_missing == (0 if source == "echo" else 20)
    reported = transitions.take(np.flatnonzero(np.any(transitions.obs != transitions.next_obs, axis=1)))
    assert len(reported) == len(transitions) - 20 and wrong_labels(reported, log.truth)[0] == 0
    assert summary.label_disagreements <= 0.005 * len(transitions)
    assert summary.terminated == log.failures and crossing(transitions, log) == 0


def test_a_bool_flag_ends_an_episode_once_not_at_each_change_of_value():
    log = synthesize_log(50.0, 12, seed=5)
    _, summary = build_transitions(log.messages, RobotMapping.from_dict(MAPPING))
    assert summary.episode_ends == 12 and summary.resets == 12 and summary.episodes == 12


def test_a_reset_signal_and_a_counter_mark_the_jump():
    """A robot that publishes its final state, then a reset (Empty, or a counter) a tick later."""
    ms = 1_000_000
    for kind, type_name, fields in (("reset", "std_msgs/msg/Empty", lambda e: {}),
                                    ("counter", "std_msgs/msg/UInt32", lambda e: {"data": e})):
        messages, t = [], 10**18
        for episode in range(3):
            if episode:
                messages.append(("/rig/restart", t + 20 * ms, new_message(type_name, fields(episode))))
                t += 20 * ms
            for k in range(10):
                t += 20 * ms
                msg = new_message("sensor_msgs/msg/JointState", {
                    "header.stamp.sec": t // 10**9, "header.stamp.nanosec": t % 10**9, "name": ["trolley", "swing"],
                    "position": [episode * 10.0 + k, 0.0], "velocity": [0.0, 0.0]})
                messages.append(("/rig/state", t + ms, msg))
                messages.append(("/rig/force", t + 3 * ms, new_message("std_msgs/msg/Float64", {"data": 10.0})))
                messages.append(("/rig/score", t + ms + 10_000, new_message("std_msgs/msg/Float32", {"data": 1.0})))
        mapping = copy.deepcopy(MAPPING)
        mapping["episode"] = {"topic": "/rig/restart", "type": type_name}
        transitions, summary = build_transitions(sorted(messages, key=lambda m: m[1]), RobotMapping.from_dict(mapping))
        assert summary.resets == 2 and summary.reset == 2 and summary.terminated == 0 and summary.truncated == 2
        assert np.all(transitions.next_obs[:, 0] - transitions.obs[:, 0] == 1.0), kind  # no jump kept
        assert [b - a for a, b in transitions.episode_bounds()] == [9, 9, 9]


def test_max_steps_and_time_limit_truncate_an_end_flag():
    log = synthesize_log(50.0, 15, seed=6)
    for limit in ({"max_steps": 200}, {"time_limit": 200 * 0.02}):
        mapping = copy.deepcopy(MAPPING)
        del mapping["episode"]["max_steps"]
        mapping["episode"].update(limit)
        _, summary = build_transitions(log.messages, RobotMapping.from_dict(mapping))
        assert (summary.terminated, summary.truncated) == (log.failures, log.truncations), limit
    del mapping["episode"]["time_limit"]
    _, summary = build_transitions(log.messages, RobotMapping.from_dict(mapping))
    assert (summary.terminated, summary.truncated) == (15, 0)  # no limit declared: every end is terminal


def test_a_command_older_than_the_hold_timeout_labels_nothing():
    log = synthesize_log(50.0, 5, seed=7)
    silent = [m for m in log.messages if not (m[0] == "/rig/force" and 200 <= m[1] // 20_000_000 % 1000 < 210)]
    mapping = copy.deepcopy(MAPPING)
    mapping["command"]["hold_timeout"] = 0.05
    _, held = build_transitions(silent, RobotMapping.from_dict(MAPPING))
    _, timed_out = build_transitions(silent, RobotMapping.from_dict(mapping))
    assert held.no_command == 0 and held.windows_without_command > timed_out.windows_without_command
    assert timed_out.no_command >= 5


@settings(max_examples=30)
@given(rate=st.sampled_from([20.0, 50.0, 200.0, 500.0]), seed=st.integers(0, 10_000), loaded=st.booleans())
def test_no_reset_jump_is_ever_a_transition(rate, seed, loaded):
    log = synthesize_log(rate, 4, seed=seed, epsilon=0.9, loaded=loaded)
    transitions, summary = build_transitions(log.messages, RobotMapping.from_dict(MAPPING))
    assert summary.resets == 4 and crossing(transitions, log) == 0
    assert summary.terminated + summary.truncated == 4


@pytest.mark.parametrize(("episode", "message"), [
    ({"kind": "counter", "type": "std_msgs/msg/Empty"}, "episode.kind: 'counter' needs a field"),
    ({"kind": "ends"}, "episode.kind: must be one of counter, end, reset"),
    ({"final_state": "lost"}, "episode.final_state: must be one of published, omitted"),
    ({"max_steps": 1.5}, "episode.max_steps: must be an integer"),
    ({"time_limit": 0}, "episode.time_limit: must be > 0"),
    ({"type": "std_msgs/msg/String"}, "episode.type: type mismatch"),
])
def test_bad_episode_sections_are_one_line_errors(episode, message):
    mapping = copy.deepcopy(MAPPING)
    mapping["episode"].update(episode)
    with pytest.raises(MappingError, match=f"^{message}"):
        RobotMapping.from_dict(mapping)


@pytest.mark.parametrize(("section", "value", "message"), [
    ("reward", {"topic": "/rig/score", "type": "std_msgs/msg/String"}, "reward.field: type mismatch"),
    ("reward", {"topic": "/rig/score"}, "reward.type: missing key"),
    ("applied", {"topic": "/rig/force", "type": "std_msgs/msg/Float64"}, "command.applied.topic: '/rig/force' is"),
    ("applied", {"topic": "/rig/state", "type": "sensor_msgs/msg/Imu", "field": "linear_acceleration.x"},
     "command.applied.type: '/rig/state' is an observation input"),
    ("applied", {"topic": "/a", "type": "std_msgs/msg/Float64", "scale": 0}, "command.applied.scale: must not be 0"),
])
def test_bad_reward_and_applied_sections_are_one_line_errors(section, value, message):
    mapping = copy.deepcopy(MAPPING)
    if section == "reward":
        mapping["reward"] = value
    else:
        mapping["command"]["applied"] = value
    with pytest.raises(MappingError, match=f"^{message}"):
        RobotMapping.from_dict(mapping)


def test_the_cli_reports_ambiguity_and_info_the_robots_own_episodes(tmp_path, capsys):
    from cq2l_ros.cli import main
    from cq2l_ros.data.bags import read_bag
    from cq2l_ros.robot.bags import TypedBagWriter

    log = synthesize_log(50.0, 10, seed=8)
    with TypedBagWriter(tmp_path / "log", "mcap") as writer:
        for topic, type_name in (("/rig/state", "sensor_msgs/msg/JointState"), ("/rig/force", "std_msgs/msg/Float64"),
                                 ("/rig/score", "std_msgs/msg/Float32"), ("/rig/finished", "std_msgs/msg/Bool")):
            writer.add_topic(topic, type_name)
        for topic, stamp, msg in log.messages:
            writer.write(topic, stamp, msg)
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(MAPPING))
    assert main(["robot-transitions", str(tmp_path / "log"), "--mapping", str(tmp_path / "rig.yaml"),
                 "-o", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "(" + str(log.failures) + " terminal, " in printed and "windows without command" in printed
    meta = read_bag(tmp_path / "out", n_actions=2).metadata
    assert meta["robot_summary"]["resets"] == 10 and "windows_with_several" in meta["robot_summary"]
    assert meta["episodes"] == 10 and meta["mean_return"] == pytest.approx(np.mean(log.returns))
    assert main(["info", str(tmp_path / "log"), "--mapping", str(tmp_path / "rig.yaml"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 10 and info["mean_return"] == pytest.approx(np.mean(log.returns))
    assert info["max_return"] == max(log.returns) and info["terminated"] == log.failures
    assert info["truncated"] == log.truncations


def test_stamps_on_another_clock_are_moved_onto_the_recorders():
    """A robot stamping on its own clock (sim time from zero): the offset is found, labels stay right."""
    log = synthesize_log(200.0, 10, seed=9)
    shifted = []
    for topic, stamp, msg in log.messages:
        if topic == "/rig/state":
            ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec - 1_700_000_000 * 10**9 + 5 * 10**9
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
        shifted.append((topic, stamp, msg))
    transitions, summary = build_transitions(shifted, RobotMapping.from_dict(MAPPING))
    assert summary.clock_offset_ms == pytest.approx((1_700_000_000 - 5) * 1e3, abs=1.0)
    assert wrong_labels(transitions, log.truth)[0] <= 0.005 * len(transitions) and summary.resets == 10


def test_a_counter_received_before_a_late_terminal_state_still_marks_the_jump():
    """The package's robot style (final state published, the counter a tick later, then the first
    state): the terminal state reaches the recorder after the counter; the jump is still the pair
    after the terminal state, and the terminal step stays a transition.
    """
    ms = 1_000_000
    mapping = {"observation": MAPPING["observation"], "command": MAPPING["command"], "reward": "1.0",
               "done": "abs(nx0) > 100", "episode": {"topic": "/rig/episode", "type": "std_msgs/msg/UInt32"}}
    messages, t = [], 10**18
    for episode in range(3):
        if episode:
            t += 20 * ms  # the reset tick
            messages.append(("/rig/episode", t + ms, new_message("std_msgs/msg/UInt32", {"data": episode})))
        for k in range(10):
            t += 20 * ms
            x = 1000.0 if k == 9 else episode * 10.0 + k  # the last state of each episode is terminal
            msg = new_message("sensor_msgs/msg/JointState", {
                "header.stamp.sec": t // 10**9, "header.stamp.nanosec": t % 10**9, "name": ["trolley", "swing"],
                "position": [x, 0.0], "velocity": [0.0, 0.0]})
            late = 25 * ms if k == 9 else ms  # received after the counter of the reset tick
            messages.append(("/rig/state", t + late, msg))
            messages.append(("/rig/force", t + 3 * ms, new_message("std_msgs/msg/Float64", {"data": 10.0})))
    transitions, summary = build_transitions(sorted(messages, key=lambda m: m[1]), RobotMapping.from_dict(mapping))
    assert summary.resets == 2 and summary.terminated == 3 and summary.truncated == 0
    assert [b - a for a, b in transitions.episode_bounds()] == [9, 9, 9]
    assert np.all(transitions.obs[:, 0] < 100) and np.all(transitions.next_obs[transitions.terminated, 0] == 1000.0)
