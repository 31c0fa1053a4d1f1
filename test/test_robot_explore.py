"""Exploration on policy_node's robot serving path, over real DDS: off by default (the greedy
action's command), epsilon-greedy and Boltzmann within the action table, counted, live and
bounded, and never instead of the safe command.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped
from rclpy.parameter import Parameter
from rosutil import Graph, params
from sensor_msgs.msg import JointState

from cq2l_ros.nodes.robot_io import COMMAND_QOS

MAPPING = "config/robot_cartpole.yaml"
#: chi-square critical values at a false-alarm rate of 1e-3 (one test in 1,000 fails by chance).
CHI2_CRITICAL_1E3 = {1: 10.828, 2: 13.816}
#: How long a burst of states waits for its last answers.
ANSWERS_SETTLE = 5.0


def stamped_mapping(tmp_path) -> str:
    """The bundled CartPole mapping with a stamped command, so each answer names its observation."""
    path = tmp_path / "stamped.yaml"
    path.write_text(open(MAPPING).read().replace("std_msgs/msg/Float64", "geometry_msgs/msg/TwistStamped")
                    .replace("{data: -1.0}", "{twist.linear.x: -1.0}").replace("{data: 1.0}", "{twist.linear.x: 1.0}")
                    .replace("safe: {data: 0.0}", "safe: {}"))
    return str(path)


def stamp_of(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


class StampedRobot:
    """Publishes joint states and collects the TwistStamped commands, keyed by the stamp they answer."""

    def __init__(self, graph: Graph) -> None:
        self.graph = graph
        self.node = graph.node("robot")
        self.pub = self.node.create_publisher(JointState, "joint_states", COMMAND_QOS)
        self.answers: dict[int, list[float]] = {}
        self.node.create_subscription(TwistStamped, "cmd", self.on_command, COMMAND_QOS)

    def on_command(self, msg: TwistStamped) -> None:
        self.answers.setdefault(stamp_of(msg), []).append(msg.twist.linear.x)

    def burst(self, states: np.ndarray, age: float = 0.0, period: float = 0.01) -> dict[int, np.ndarray]:
        """Publish ``states`` (rows x, x_dot, theta, theta_dot) ``period`` apart; {stamp: state} sent."""
        sent = {}
        for state in states:
            msg = JointState(name=["cart", "pole"], position=[float(state[0]), float(state[2])],
                             velocity=[float(state[1]), float(state[3])])
            stamp = self.node.get_clock().now().nanoseconds - int(age * 1e9)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
            self.pub.publish(msg)
            sent[stamp] = state
            deadline = time.monotonic() + period
            self.graph.spin_until(lambda d=deadline: time.monotonic() >= d, period + 1)
        self.graph.spin_until(lambda: all(s in self.answers for s in sent), ANSWERS_SETTLE)
        return sent


def states(n: int, seed: int) -> np.ndarray:
    """CartPole states spread over where a policy's Q-values change their greedy action."""
    return np.random.default_rng(seed).normal(0.0, [0.5, 0.5, 0.05, 0.5], size=(n, 4))


@pytest.fixture
def served(graph, tmp_path):
    """``start(**params)``: a policy_node serving a two-network CartPole model through the stamped
    mapping, and a robot matched to it; returns (node, robot, reference policy).
    """
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    mapping = stamped_mapping(tmp_path)

    def start(**overrides):
        node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
            **{"mapping_file": mapping, "subscribe_model": False, "checkpoint": str(ckpt), **overrides})))
        robot = StampedRobot(graph)
        assert graph.spin_until(lambda: node.count_subscribers("cmd") > 0 and robot.pub.get_subscription_count() > 0)
        return node, robot, GreedyPolicy(Checkpoint.load(ckpt))

    return start


def answered(robot: StampedRobot, sent: dict[int, np.ndarray], reference) -> tuple[np.ndarray, np.ndarray]:
    """(greedy action, command) of every state sent that was answered (the newest-only reader may
    skip a state; none is answered twice).
    """
    pairs = [(int(reference.act(np.asarray(sent[s]))), robot.answers[s]) for s in sent if s in robot.answers]
    assert all(len(commands) == 1 for _, commands in pairs)
    assert len(pairs) >= 0.8 * len(sent), f"{len(pairs)} of {len(sent)} states answered"
    return np.array([g for g, _ in pairs]), np.array([c[0] for _, c in pairs])


def test_exploration_is_off_by_default_and_answers_the_greedy_action(served):
    node, robot, reference = served()
    assert node.explore == "none"
    sent = robot.burst(states(150, seed=1))
    greedy, commands = answered(robot, sent, reference)
    assert 0.2 < greedy.mean() < 0.8  # states on both sides of the policy's decision
    # The greedy action's entry of the table, exactly (the table holds -1.0 and 1.0).
    assert np.array_equal(commands, np.where(greedy == 1, 1.0, -1.0))
    assert node.explored == 0 and node.commands >= len(commands)


def test_epsilon_one_spreads_the_commands_over_the_action_table_and_counts_them(served):
    node, robot, reference = served(explore="epsilon", epsilon=1.0, seed=7)
    sent = robot.burst(states(300, seed=2))
    greedy, commands = answered(robot, sent, reference)
    assert set(np.unique(commands)) <= {-1.0, 1.0}  # entries of the table only, never the safe 0
    chosen = (commands > 0).astype(int)
    counts = np.bincount(chosen, minlength=2)
    expected = len(chosen) / 2
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < CHI2_CRITICAL_1E3[1], counts  # uniform over the 2 actions
    # Independent of the greedy action: about half of each agree with it.
    assert 0.3 < np.mean(chosen == greedy) < 0.7
    # Every command off the greedy action is counted (the node answered maybe more than we paired).
    assert node.explored >= int(np.sum(chosen != greedy)) and node.explored <= node.commands
    assert node.commands == len(robot.answers) - sum(node.safe.values())


def test_exploration_is_live_and_bounded(served):
    node, robot, reference = served()
    refused = node.set_parameters([Parameter("explore", value="softmax")])[0]
    assert not refused.successful and "explore" in refused.reason
    assert not node.set_parameters([Parameter("epsilon", value=1.5)])[0].successful
    assert not node.set_parameters([Parameter("temperature", value=0.0)])[0].successful
    assert node.explore == "none" and node.epsilon == 0.1
    assert node.set_parameters([Parameter("explore", value="epsilon"), Parameter("epsilon", value=1.0)])[0].successful
    sent = robot.burst(states(60, seed=3))
    greedy, commands = answered(robot, sent, reference)
    assert np.any((commands > 0).astype(int) != greedy)  # 60 coin flips all agreeing: 2**-60
    assert node.set_parameters([Parameter("explore", value="none")])[0].successful
    before = node.explored
    sent = robot.burst(states(60, seed=4))
    greedy, commands = answered(robot, sent, reference)
    assert np.array_equal(commands, np.where(greedy == 1, 1.0, -1.0)) and node.explored == before


def test_boltzmann_follows_the_softmax_of_the_q_values(served):
    node, _, _ = served(explore="boltzmann", temperature=0.5, seed=3)
    q = np.array([1.0, 1.5])
    draws = np.array([node._exploring(int(np.argmax(q)), q) for _ in range(4000)])
    p = np.exp(q / 0.5) / np.exp(q / 0.5).sum()
    counts = np.bincount(draws, minlength=2)
    chi2 = float(((counts - 4000 * p) ** 2 / (4000 * p)).sum())
    assert chi2 < CHI2_CRITICAL_1E3[1], (counts, p)
    # Q-values far apart at a small temperature: no overflow, the greedy action.
    node.temperature = 1e-6
    assert {node._exploring(1, np.array([-1e30, 1e30])) for _ in range(50)} == {1}


@pytest.mark.parametrize("case", ["stale", "disagreement"])
def test_the_safe_command_wins_over_exploration(served, case):
    overrides = {"explore": "epsilon", "epsilon": 1.0}
    if case == "disagreement":
        overrides["disagreement_threshold"] = 0.0  # the two networks never agree exactly
    node, robot, _ = served(**overrides)
    sent = robot.burst(states(80, seed=5), age=1.0 if case == "stale" else 0.0)  # max_age is 0.1 s
    answers = [robot.answers[s] for s in sent if s in robot.answers]
    assert len(answers) >= 0.8 * len(sent)
    assert all(a == [0.0] for a in answers)  # the safe command, every one
    assert node.safe[case] >= len(answers) and node.commands == 0 and node.explored == 0
