"""policy_node's mapping_file is live: a ``ros2 param set`` (the parameter services, over real DDS)
swaps the action table between two answers; a bad file, a mapping that does not fit the served
model, or a switch between the observation/action interface and a mapping is refused with a
reason, and the old table keeps serving.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import JointState
from test_parameters import ParamClient, params
from test_robot_mode import MAPPING, STATE, Robot, joint_state, policy_node

from cq2l_ros.nodes.robot_io import COMMAND_QOS


@pytest.fixture
def checkpoint(tmp_path):
    from cq2l_ros.learners import Learner, make_config

    return str(Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json"))


def variant(tmp_path, name: str, *replacements: tuple[str, str]) -> str:
    """The bundled CartPole mapping with ``replacements`` made, written to ``tmp_path / name``."""
    text = open(MAPPING).read()
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def serving(graph, checkpoint):
    node = policy_node(graph, checkpoint=checkpoint)
    robot = Robot(graph)
    client = ParamClient(graph, "policy_node")
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)
    return node, robot, client


def test_a_new_action_table_takes_effect_on_the_next_answer(graph, tmp_path, checkpoint):
    node, robot, client = serving(graph, checkpoint)
    robot.send(graph)
    first = robot.commands[-1].data
    assert first in (-1.0, 1.0)
    doubled = variant(tmp_path, "doubled.yaml", ("{data: -1.0}", "{data: -2.0}"), ("{data: 1.0}", "{data: 2.0}"))
    publisher = node.command.publisher
    result = client.set(mapping_file=doubled)
    assert result.successful, result.reason
    assert client.get("mapping_file") == doubled
    robot.send(graph)  # built by the new mapping: it fits the robot's messages, so it serves
    assert node.mapping.path == doubled
    assert robot.commands[-1].data == 2 * first  # the same action, the new table's command
    assert node.command.publisher is publisher  # same topic and type: the same publisher
    robot.send(graph, age=1.0)
    assert robot.commands[-1].data == 0.0 and node.safe["stale"] == 1  # the safe command still works
    # The same path again reloads the file: an edited table is taken in place.
    edited = open(doubled).read().replace("2.0}", "4.0}").replace("safe: {data: 0.0}", "safe: {data: 0.5}")
    open(doubled, "w").write(edited)
    assert client.set(mapping_file=doubled).successful
    robot.send(graph)
    assert robot.commands[-1].data == 4 * first
    robot.send(graph, age=1.0)
    assert robot.commands[-1].data == 0.5


def test_without_a_model_any_size_is_taken_and_the_model_must_fit_it(graph, tmp_path, checkpoint):
    from std_msgs.msg import String

    from cq2l_ros.checkpoint import Checkpoint
    from cq2l_ros.nodes.common import MODEL_QOS

    node = policy_node(graph, subscribe_model=True)
    client = ParamClient(graph, "policy_node")
    three = variant(tmp_path, "three.yaml", ("- {data: 1.0}", "- {data: 1.0}\n    - {data: 0.5}"))
    assert client.set(mapping_file=three).successful and node.mapping.n_actions == 3
    models = graph.node("trainer").create_publisher(String, "cq2l/policy_model", MODEL_QOS)
    models.publish(String(data=Checkpoint.load(checkpoint).to_json()))
    assert graph.spin_until(lambda: node.models_rejected == 1, 5)  # 2 actions: does not fit the table of 3
    assert node.policy is None


def test_a_bad_file_or_a_mapping_that_does_not_fit_is_refused_and_the_old_table_serves(graph, tmp_path, checkpoint):
    node, robot, client = serving(graph, checkpoint)
    robot.send(graph)
    first = robot.commands[-1].data
    mapping = node.mapping
    typo = variant(tmp_path, "typo.yaml", ("position.pole", "positon.pole"))
    three = variant(tmp_path, "three.yaml", ("- {data: 1.0}", "- {data: 1.0}\n    - {data: 0.5}"))
    five = variant(tmp_path, "five.yaml", ("velocity.pole]", "velocity.pole, effort.pole]"))
    refusals = {
        typo: r"^parameter mapping_file: .*typo.yaml: observation.inputs\[0\].fields\[2\]",
        str(tmp_path / "missing.yaml"): r"^parameter mapping_file: .*missing.yaml: cannot read",
        three: r"^parameter mapping_file: .*three.yaml gives 4 inputs and 3 actions, the model .* 4 and 2",
        five: r"^parameter mapping_file: .*five.yaml gives 5 inputs and 2 actions, the model .* 4 and 2",
        "": r"^parameter mapping_file: .*interface.*restart",
    }
    for path, reason in refusals.items():
        result = client.set(mapping_file=path)
        assert not result.successful, path
        assert "\n" not in result.reason and re.match(reason, result.reason), result.reason
    assert client.get("mapping_file") == MAPPING and node.mapping is mapping
    robot.send(graph)
    assert robot.commands[-1].data == first  # the old table keeps serving


def test_a_new_command_topic_and_new_inputs_replace_the_publisher_and_the_subscriptions(graph, tmp_path, checkpoint):
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy

    node, robot, client = serving(graph, checkpoint)
    moved = variant(tmp_path, "moved.yaml", ("topic: joint_states", "topic: arm/joint_states"),
                    ("topic: cmd", "topic: cmd_vel"), ("std_msgs/msg/Float64", "geometry_msgs/msg/TwistStamped"),
                    ("{data: -1.0}", "{twist.linear.x: -3.0}"), ("{data: 1.0}", "{twist.linear.x: 3.0}"),
                    ("safe: {data: 0.0}", "safe: {}"))
    arm = graph.node("arm")
    states = arm.create_publisher(JointState, "arm/joint_states", COMMAND_QOS)
    commands = []
    arm.create_subscription(TwistStamped, "cmd_vel", commands.append, COMMAND_QOS)
    node.inputs.skipped["joint_states position.pole"] = 2  # counters survive the rebuild
    robot.send(graph)  # serving
    result = client.set(mapping_file=moved)
    assert result.successful, result.reason
    # The new subscription and publisher are there beside the old ones until a first message fits.
    assert graph.spin_until(lambda: states.get_subscription_count() > 0 and node.count_subscribers("cmd_vel") > 0)
    assert robot.pub.get_subscription_count() == 1 and node.mapping.path == MAPPING
    robot.send(graph)
    assert robot.commands[-1].data in (-1.0, 1.0)  # the old mapping still serves
    count = len(robot.commands)
    sent = joint_state(arm, STATE)
    states.publish(sent)
    assert graph.spin_until(lambda: len(commands) == 1, 5)
    # Then the old subscription and publisher are gone.
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() == 0 and node.count_publishers("cmd") == 0)
    action = GreedyPolicy(Checkpoint.load(checkpoint)).act(np.array(STATE))
    assert commands[0].twist.linear.x == (3.0 if action == 1 else -3.0)
    assert commands[0].header.stamp == sent.header.stamp
    assert node.inputs.skipped == {"joint_states position.pole": 2}
    assert len(robot.commands) == count  # nothing more on the old topic


def test_an_unmapped_policy_refuses_a_mapping_at_run_time(graph, tmp_path, checkpoint):
    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=checkpoint)))
    client = ParamClient(graph, "policy_node")
    result = client.set(mapping_file=MAPPING)
    assert not result.successful and "interface" in result.reason and "restart" in result.reason
    assert node.mapping is None and client.get("mapping_file") == ""
    assert client.set(mapping_file="").successful  # no change is no switch
