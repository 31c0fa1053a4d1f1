"""A second robot shape over real DDS: the simulated MountainCar robot (joint ``car``, a
``std_msgs/Float64MultiArray`` command, reward and episode ends on topics of their own) through
``config/robot_mountaincar.yaml``: record, transitions, train, serve, drive.
"""

from __future__ import annotations

import numpy as np
import pytest
from rosutil import Graph, params
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float32, Float64MultiArray

from cq2l_ros import protocol
from cq2l_ros.behavior import energy_pumping
from cq2l_ros.evaluation import make_env
from cq2l_ros.nodes.robot_io import COMMAND_QOS, SENSOR_QOS

MAPPING = "config/robot_mountaincar.yaml"
ENV_ID = "MountainCar-v0"
# Types named, not taken from the graph: a publisher of an earlier test in this ROS domain (a
# CartPole robot's Float64 cmd) may still be in discovery, and one context cannot hold a topic
# under two types (the bridge's Float64MultiArray subscription would then fail).
TOPICS = ["joint_states:sensor_msgs/msg/JointState", "cmd:std_msgs/msg/Float64MultiArray",
          "episode:std_msgs/msg/UInt32", "reward:std_msgs/msg/Float32", "episode_end:std_msgs/msg/Bool"]


def physics_actions(transitions) -> list[set[int]]:
    """For each transition, the MountainCar-v0 actions whose step from its state gives its next
    state (several where a bound makes them equal: the left wall, the speed limit; none: not one step).
    """
    env = make_env(ENV_ID).unwrapped
    env.reset(seed=0)
    out = []
    for obs, nxt in zip(transitions.obs, transitions.next_obs):
        fits = set()
        for action in range(3):
            env.state = np.array(obs, dtype=np.float64)
            env.step(action)
            if np.allclose(env.state, nxt, rtol=0.0, atol=1e-9):
                fits.add(action)
        out.append(fits)
    return out


class Behaviour:
    """An epsilon-random energy-pumping controller: one Float64MultiArray push per joint state,
    once ``ready()`` holds (the recorder is subscribed)."""

    def __init__(self, graph: Graph, epsilon: float, seed: int, ready) -> None:
        self.node = graph.node("behaviour")
        self.rng, self.epsilon, self.ready = np.random.default_rng(seed), epsilon, ready
        self.pub = self.node.create_publisher(Float64MultiArray, "cmd", COMMAND_QOS)
        self.node.create_subscription(JointState, "joint_states", self.on_state, SENSOR_QOS)
        self.sent = 0

    def on_state(self, msg: JointState) -> None:
        if not self.ready():
            return
        obs = np.array([msg.position[0], msg.velocity[0]])
        action = int(self.rng.integers(3)) if self.rng.random() < self.epsilon else energy_pumping(obs)
        self.pub.publish(Float64MultiArray(data=[float(action - 1)]))
        self.sent += 1


def record(graph: Graph, tmp_path, episodes: int, rate_hz: float, driver_factory):
    """Record ``episodes`` of the simulated MountainCar robot driven by ``driver_factory(ready)``;
    (bag, bridge summary, per-step reports seen on reward / episode_end)."""
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    bag = tmp_path / "mountaincar_log"
    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(
        output=str(bag), topics=TOPICS, obs_dim=2, n_actions=3)))
    reports = {"reward": [], "episode_end": []}
    listener = graph.node("listener")
    listener.create_subscription(Float32, "reward", lambda m: reports["reward"].append(m.data), COMMAND_QOS)
    listener.create_subscription(Bool, "episode_end", lambda m: reports["episode_end"].append(m.data), COMMAND_QOS)
    bridge = GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", env_id=ENV_ID, episodes=episodes, rate_hz=rate_hz, publish_transitions=False,
        command_type="std_msgs/msg/Float64MultiArray"))

    def ready() -> bool:
        """The recorder subscribes each topic once its publisher is there (cmd: the driver's); the
        driver answers only once a state has reached it, so the log holds every step's state."""
        return len(recorder.subscribed) == len(TOPICS) and recorder.counts.get("/joint_states", 0) > 0

    driver = driver_factory(ready)
    graph.add(bridge)
    assert graph.spin_until(ready, 20), recorder.subscribed
    assert graph.spin_until(lambda: bridge.done.done(), 60)
    graph.spin_for(0.3)  # the last messages reach the recorder
    recorder.on_shutdown()
    for node in (driver.node, recorder, listener, bridge):  # what comes next drives the robot itself
        graph.executor.remove_node(node)
        graph.nodes.remove(node)
        node.destroy_node()
    return bag, bridge.summary(), reports, driver


def test_robot_mountaincar_log_has_the_applied_labels_and_the_robots_rewards_and_episodes(graph, tmp_path):
    from cq2l_ros.robot.transitions import read_robot_bag

    bag, summary, reports, driver = record(graph, tmp_path, episodes=3, rate_hz=100.0,
                                           driver_factory=lambda ready: Behaviour(graph, 0.3, 1, ready))
    assert summary["episodes"] == 3 and summary["command_type"] == "std_msgs/msg/Float64MultiArray"
    assert driver.sent > 0 and summary["rejected_commands"] == 0
    # One reward and one end flag per step, true on each episode's last step only.
    assert len(reports["reward"]) == len(reports["episode_end"]) == summary["steps"]
    assert sum(reports["reward"]) == pytest.approx(sum(summary["returns"]))
    assert sum(reports["episode_end"]) == 3 and reports["episode_end"][-1]

    transitions, counts = read_robot_bag(bag, MAPPING)
    # Every step is a transition, labelled by what the robot applied, rewarded as the robot said.
    assert len(transitions) == summary["steps"], counts.to_dict()
    assert counts.episodes == 3 and counts.resets == 2 and counts.skipped_total == 0
    assert float(transitions.rewards.sum()) == pytest.approx(sum(summary["returns"]))
    truth = physics_actions(transitions)
    assert all(truth), [i for i, t in enumerate(truth) if not t]  # no reset jump, no lost step
    wrong = [i for i, (t, a) in enumerate(zip(truth, transitions.actions)) if int(a) not in t]
    assert wrong == []
    # The robot's time limit is the mapping's max_steps: a 200-step episode is truncated, a
    # shorter one reached the goal (terminal); the log's last episode has no next one.
    reached = [r > -200 for r in summary["returns"]]
    assert int(transitions.terminated.sum()) == sum(reached)
    assert int(transitions.truncated.sum()) == sum(not r for r in reached)
    assert not np.any(transitions.terminated.astype(bool) & transitions.truncated.astype(bool))


def test_robot_mountaincar_round_trip_train_serve_drive(graph, tmp_path, capsys):
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.cli import main
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode, SimulatedRobot
    from cq2l_ros.nodes.policy_node import PolicyNode

    bag, summary, _, _ = record(graph, tmp_path, episodes=2, rate_hz=100.0,
                                driver_factory=lambda ready: Behaviour(graph, 0.3, 2, ready))
    run = tmp_path / "run"
    assert main(["train", str(bag), "--mapping", MAPPING, "--steps", "200", "--seed", "0", "--eval-every", "0",
                 "--select", "none", "--quiet", "--out", str(run)]) == 0
    err = capsys.readouterr().err
    assert f"{summary['steps']} transitions" in err and "2 episodes" in err, err
    checkpoint = Checkpoint.load(run / "checkpoint.json")
    assert checkpoint.task.obs_dim == 2 and checkpoint.task.n_actions == 3

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
        mapping_file=MAPPING, checkpoint=str(run / "checkpoint.json"), subscribe_model=False)))
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", env_id=ENV_ID, episodes=1, rate_hz=100.0, split=protocol.TEST,
        command_type="std_msgs/msg/Float64MultiArray")))
    assert graph.spin_until(lambda: bridge.done.done(), 60)
    result = bridge.summary()
    assert bridge.exit_code == 0 and result["episodes"] == 1 and result["rejected_commands"] == 0
    # Every command the policy sent reached the robot (the safe command after the last step may
    # come when it has stopped); most steps had an answer of their own, even on a loaded machine.
    assert node.commands <= result["commands"] <= node.commands + sum(node.safe.values())
    assert node.commands > 0.5 * result["steps"], (node.commands, node.safe, result)
    if result["stale_command_ticks"] == 0:  # every step its own answer: the served policy step by step
        policy = GreedyPolicy(checkpoint)
        env = make_env(ENV_ID)
        robot = SimulatedRobot(ENV_ID, env)
        obs, _ = env.reset(seed=protocol.episode_seed(protocol.TEST, 0, 0))
        total, done = 0.0, False
        while not done:
            state = np.asarray(env.unwrapped.state, dtype=np.float64)
            _, reward, terminated, truncated, _ = env.step(robot.action(float(policy.act(state)) - 1.0))
            total += float(reward)
            done = terminated or truncated
        assert result["returns"] == [total]


def test_the_robot_reads_each_command_type_and_refuses_an_empty_array():
    from geometry_msgs.msg import Twist, TwistStamped
    from std_msgs.msg import Float64

    from cq2l_ros.nodes.gym_bridge_node import COMMAND_TYPES, command_value

    twist, stamped = Twist(), TwistStamped()
    twist.linear.x = stamped.twist.linear.x = -0.5
    assert [command_value(m) for m in (Float64(data=0.25), twist, stamped, Float64MultiArray(data=[1.0, 7.0]))] \
        == [0.25, -0.5, -0.5, 1.0]
    assert command_value(Float64MultiArray(data=[])) is None  # counted as a rejected command
    assert "std_msgs/msg/Float64MultiArray" in COMMAND_TYPES
