"""The robot interface end to end over real DDS: the robot-mode gym bridge, policy_node serving
through a robot mapping, and the safety rules (stale observation, no model, disagreement).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np
import pytest
from geometry_msgs.msg import Twist
from rosutil import Graph, params
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32, Float64, UInt32

from cq2l_ros import protocol
from cq2l_ros.evaluation import make_env
from cq2l_ros.nodes.robot_io import COMMAND_QOS, SENSOR_QOS


def play_directly(controller, episodes: int, env_id: str = "CartPole-v0", split: str = protocol.VALIDATION,
                  seed: int = 0) -> list[float]:
    """Returns of ``controller(state) -> command in [-1, 1]`` on the task itself, one command per step
    (what the robot does when no tick is stale), on the bridge's reset seeds.
    """
    from cq2l_ros.nodes.gym_bridge_node import SimulatedRobot

    env = make_env(env_id)
    robot = SimulatedRobot(env_id, env)
    returns = []
    for episode in range(episodes):
        env.reset(seed=protocol.episode_seed(split, seed, episode))
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(robot.action(controller(env.unwrapped.state)))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def lean(state) -> float:
    """A hand-made CartPole controller: push towards the side the pole leans to (returns 30-40)."""
    return 1.0 if state[2] > 0 else -1.0


class Driver:
    """Answers each joint_states message with ``controller`` of the state, on ``cmd``."""

    def __init__(self, graph: Graph, controller, msg_type=Float64, limit: int | None = None) -> None:
        self.node = graph.node("driver")
        self.controller, self.msg_type, self.limit = controller, msg_type, limit
        self.states: list[JointState] = []
        self.episodes: list[int] = []
        self.returns: list[float] = []
        self.sent = 0
        self.pub = self.node.create_publisher(msg_type, "cmd", COMMAND_QOS)
        self.node.create_subscription(JointState, "joint_states", self.on_state, SENSOR_QOS)
        self.node.create_subscription(UInt32, "episode", lambda m: self.episodes.append(m.data), 10)
        self.node.create_subscription(Float32, "episode_return", lambda m: self.returns.append(m.data), 10)

    def on_state(self, msg: JointState) -> None:
        self.states.append(msg)
        if self.limit is not None and self.sent >= self.limit:
            return
        state = [msg.position[0], msg.velocity[0], msg.position[1], msg.velocity[1]]
        u = self.controller(state)
        cmd = Float64(data=u) if self.msg_type is Float64 else Twist()
        if self.msg_type is Twist:
            cmd.linear.x = u
        self.pub.publish(cmd)
        self.sent += 1


class SimClock:
    """A /clock of the test's own, for nodes with ``use_sim_time``: a robot bridge on it ticks
    only when the test says, so a test does not depend on the machine's speed.
    """

    def __init__(self, graph: Graph) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self.graph, self.now_ns = graph, 0
        self.pub = graph.node("sim_clock").create_publisher(Clock, "/clock", QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE))

    def publish(self, step_ns: int) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        self.now_ns += step_ns
        self.pub.publish(Clock(clock=Time(sec=self.now_ns // 10**9, nanosec=self.now_ns % 10**9)))

    def drive(self, bridge, matched: Callable[[], bool], answered: Callable[[], bool], timeout: float = 120.0) -> None:
        """Tick ``bridge`` period by period until it is done, each tick only once ``answered()``
        (its newest state answered, the answer received): every tick has a fresh command. First
        ``matched()``: each writer of the loop knows its readers, so no sample is lost to discovery.
        """
        assert self.graph.spin_until(lambda: self.pub.get_subscription_count() > 0 and matched(), 60), \
            "the loop's writers did not match their readers"
        period_ns, deadline = round(1e9 / bridge.rate), time.monotonic() + timeout
        while not bridge.done.done():
            assert time.monotonic() < deadline, bridge.summary()
            assert self.graph.spin_until(answered), bridge.summary()
            ticks = bridge.ticks + bridge.waiting_states
            self.publish(period_ns)
            assert self.graph.spin_until(
                lambda n=ticks: bridge.ticks + bridge.waiting_states > n or bridge.done.done()), bridge.summary()


def stamp_of_msg(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def test_robot_bridge_publishes_joint_states_and_applies_the_newest_command(graph, tmp_path):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    driver = Driver(graph, lean)
    summary_file = tmp_path / "summary.json"
    # On sim time, ticked only when the driver has answered: the test does not depend on the
    # machine's speed (the robot's own command timeout is on the wall clock: off here).
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=2, rate_hz=50.0, summary_file=str(summary_file), use_sim_time=True,
        command_timeout=0.0)))

    def matched() -> bool:
        return bridge.joint_pub.get_subscription_count() == 1 == driver.pub.get_subscription_count()

    def answered() -> bool:
        return bridge.state_stamp_ns is None or (bool(driver.states) and bridge.commands == driver.sent
                                                 and stamp_of_msg(driver.states[-1]) == bridge.state_stamp_ns)

    SimClock(graph).drive(bridge, matched, answered)
    graph.spin_for(0.2)
    summary = json.loads(summary_file.read_text())
    assert summary["interface"] == "robot" and summary["episodes"] == 2 and summary["rate_hz"] == 50.0
    # The first state is the reset state of the protocol's first validation episode, as joints.
    env = make_env("CartPole-v0")
    env.reset(seed=protocol.episode_seed(protocol.VALIDATION, 0, 0))
    x, x_dot, theta, theta_dot = env.unwrapped.state
    first = driver.states[0]
    assert list(first.name) == ["cart", "pole"]
    np.testing.assert_allclose(first.position, [x, theta])
    np.testing.assert_allclose(first.velocity, [x_dot, theta_dot])
    stamps = [s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for s in driver.states]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[-1] == bridge.get_clock().now().nanoseconds  # the node clock: sim time
    assert driver.episodes == [0, 1]
    assert driver.returns == summary["returns"]
    # Every tick had a fresh command: the controller played step by step, one command per step.
    assert summary["stale_ticks_per_episode"] == [0, 0] and summary["stale_command_ticks"] == 0, summary
    assert summary["returns"] == play_directly(lean, 2)
    # One command per state published (the start state, then each step's and the second episode's
    # start state) but the final one, answered after the bridge had finished.
    assert summary["commands"] == summary["waiting_states"] + summary["steps"], summary
    assert summary["latency_p50_ms"] == 0.0  # answered within the tick, measured on the node clock
    assert summary["ticks"] == summary["steps"] + 2  # a reset and a start tick between the two episodes


def test_robot_bridge_holds_the_last_command_and_counts_stale_ticks(graph):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    driver = Driver(graph, lambda state: 1.0, msg_type=Twist, limit=1)  # one command, then silence
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=3, rate_hz=500.0, command_type="geometry_msgs/msg/Twist", command_timeout=0.0)))
    assert graph.spin_until(lambda: bridge.done.done(), 30)
    summary = bridge.summary()
    assert driver.sent == 1 and summary["commands"] == 1
    assert summary["returns"] == play_directly(lambda state: 1.0, 3)  # the one command, held
    assert summary["stale_command_ticks"] == summary["steps"] - 1  # only the first step had it fresh
    assert summary["ticks"] == summary["steps"] + 4


def test_robot_bridge_without_a_driver_gives_up_after_the_startup_timeout(graph):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=1, rate_hz=100.0, startup_timeout=0.3)))
    assert graph.spin_until(lambda: bridge.done.done(), 10)
    assert bridge.exit_code == 1 and bridge.summary()["episodes"] == 0 and bridge.summary()["ticks"] == 0


def test_robot_bridge_refuses_bad_parameters(graph):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    for bad, match in (({"interface": "serial"}, "parameter interface"),
                       ({"interface": "robot", "mode": "random"}, "parameter mode"),
                       ({"interface": "robot", "command_type": "std_msgs/msg/String"}, "parameter command_type"),
                       ({"split": "train"}, "parameter split")):
        with pytest.raises(ValueError, match=match):
            GymBridgeNode(context=graph.context, parameter_overrides=params(**bad))


# ---- policy_node through a robot mapping ------------------------------------------------------

MAPPING = "config/robot_cartpole.yaml"
STATE = [0.01, 0.2, -0.03, 0.1]  # x, x_dot, theta, theta_dot


def joint_state(node, state=STATE, age: float = 0.0, names=("cart", "pole")) -> JointState:
    msg = JointState(name=list(names))
    msg.position = [state[0], state[2]][: len(names)]
    msg.velocity = [state[1], state[3]][: len(names)]
    stamp = node.get_clock().now().nanoseconds - int(age * 1e9)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10**9)
    return msg


#: Longer than the bundled mapping's max_age and a watchdog period: the safe command the policy
#: sends once observations stop has come by then.
SILENCE_SETTLES = 0.25


class Robot:
    """Publishes joint states and collects the commands (Float64 or TwistStamped) on cmd."""

    def __init__(self, graph: Graph, msg_type=Float64) -> None:
        self.node = graph.node("robot")
        self.pub = self.node.create_publisher(JointState, "joint_states", COMMAND_QOS)
        self.commands = []
        self.node.create_subscription(msg_type, "cmd", self.commands.append, COMMAND_QOS)
        self.sent_at = -float("inf")

    def send(self, graph: Graph, **kwargs) -> None:
        """Publish a joint state and wait for its command (after the policy's watchdog has answered
        the silence since the previous one, so the command that comes is this state's).
        """
        graph.spin_for(SILENCE_SETTLES - (time.monotonic() - self.sent_at))
        count = len(self.commands)
        self.pub.publish(joint_state(self.node, **kwargs))
        self.sent_at = time.monotonic()
        assert graph.spin_until(lambda: len(self.commands) > count, 5)


def policy_node(graph: Graph, **overrides):
    from cq2l_ros.nodes.policy_node import PolicyNode

    return graph.add(PolicyNode(context=graph.context, parameter_overrides=params(
        **{"mapping_file": MAPPING, "subscribe_model": False, **overrides})))


def test_policy_serves_a_mapped_robot_stamps_its_answers_and_answers_a_missing_joint_safely(graph, tmp_path):
    from geometry_msgs.msg import TwistStamped

    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.learners import Learner, make_config

    mapping = tmp_path / "stamped.yaml"
    mapping.write_text(open(MAPPING).read().replace("std_msgs/msg/Float64", "geometry_msgs/msg/TwistStamped")
                       .replace("{data: -1.0}", "{twist.linear.x: -1.0}").replace("{data: 1.0}", "{twist.linear.x: 1.0}")
                       .replace("safe: {data: 0.0}", "safe: {}"))
    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = policy_node(graph, mapping_file=str(mapping), checkpoint=str(ckpt))
    robot = Robot(graph, TwistStamped)
    assert graph.spin_until(lambda: robot.pub.get_subscription_count() > 0 and node.count_subscribers("cmd") > 0)
    reference = GreedyPolicy(Checkpoint.load(ckpt))
    for state in ([0.01, 0.2, -0.03, 0.1], [0.5, -1.0, 0.1, 0.4], [-0.2, 0.0, 0.05, -0.3]):
        sent = joint_state(robot.node, state)
        robot.pub.publish(sent)
        count = len(robot.commands)
        assert graph.spin_until(lambda n=count: len(robot.commands) > n, 5)
        answer = robot.commands[-1]
        assert answer.header.stamp == sent.header.stamp  # the stamp of the observation it answers
        assert answer.twist.linear.x == (1.0 if reference.act(np.array(state)) == 1 else -1.0)
        # After the start a message without the pole is counted and answered with the safe command.
        robot.pub.publish(joint_state(robot.node, state, names=("cart",)))
        assert graph.spin_until(lambda n=count: len(robot.commands) > n + 1, 5)
        assert robot.commands[-1].twist.linear.x == 0.0 and node.safe["mismatch"] == len(robot.commands) // 2
    assert node.commands == 3 and sum(node.safe.values()) - node.safe["silent"] == 3
    assert node.inputs.skipped == {"joint_states position.pole": 3}


def test_policy_sends_the_safe_command_when_stale_without_a_model_or_out_of_distribution(graph, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.learners import Learner, make_config

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    waiting = policy_node(graph)  # no model
    robot = Robot(graph)
    reports = []
    robot.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        {kv.key: kv.value for kv in s.values} for s in m.status if "policy" in s.name), 10)
    assert graph.spin_until(lambda: waiting.count_subscribers("cmd") > 0 and robot.pub.get_subscription_count() > 0)
    robot.send(graph)
    assert robot.commands[-1].data == 0.0 and waiting.safe["no_model"] == 1
    graph.executor.remove_node(waiting)
    graph.nodes.remove(waiting)
    waiting.destroy_node()

    # A and B of this model differ by 0.29 on the greedy action's value at STATE.
    node = policy_node(graph, checkpoint=str(ckpt), disagreement_threshold=0.2, diagnostics_period=0.1)
    assert graph.spin_until(lambda: node.count_subscribers("cmd") > 0 and robot.pub.get_subscription_count() > 0)
    robot.send(graph, age=1.0)  # max_age is 0.1 s
    assert robot.commands[-1].data == 0.0 and node.safe["stale"] == 1
    robot.send(graph)
    assert robot.commands[-1].data == 0.0 and node.safe["disagreement"] == 1
    assert node.disagreement_last == pytest.approx(0.2864, abs=1e-3)
    node.disagreement_threshold = 0.3  # what a live parameter set does
    robot.send(graph)
    assert robot.commands[-1].data in (-1.0, 1.0) and node.commands == 1
    assert {k: v for k, v in node.safe.items() if k != "silent"} == {"stale": 1, "mismatch": 0, "no_model": 0,
                                                                    "disagreement": 1, "non_finite": 0}
    assert graph.spin_until(lambda: reports and reports[-1].get("safe_disagreement") == "1", 5)
    assert reports[-1]["safe_stale"] == "1" and float(reports[-1]["disagreement_last"]) == pytest.approx(0.2864, abs=1e-3)


def test_policy_refuses_a_bad_mapping_or_a_model_of_another_shape_at_start(graph, tmp_path):
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.nodes.policy_node import PolicyNode

    bad = tmp_path / "bad.yaml"
    bad.write_text(open(MAPPING).read().replace("position.pole", "positon.pole"))
    with pytest.raises(ValueError, match=r"^parameter mapping_file: .*bad.yaml: observation.inputs\[0\].fields\[2\]"):
        PolicyNode(context=graph.context, parameter_overrides=params(mapping_file=str(bad)))
    acrobot = Learner(make_config("cq2l", env_id="Acrobot-v1")).checkpoint().save(tmp_path / "a.json")
    with pytest.raises(ValueError, match="parameter checkpoint: .*6 inputs and 3 actions.*gives 4 and 2"):
        PolicyNode(context=graph.context, parameter_overrides=params(mapping_file=MAPPING, checkpoint=str(acrobot)))


# ---- the round trip: drive and record -> transitions -> train -> serve -> drive ------------------


def trained_checkpoint(transitions, updates: int, seed: int):
    """A CQ2L CartPole policy after ``updates`` updates on ``transitions``."""
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.training import train_offline

    learner = Learner(make_config("cq2l", seed=seed))
    train_offline(learner, transitions, updates, eval_every=0, eval_episodes=1)
    return learner.checkpoint({"updates": updates}, include_training_state=False)


def test_robot_round_trip_record_transitions_train_serve_drive(graph, tmp_path, capsys):
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.cli import main
    from cq2l_ros.data.bags import read_bag
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode
    from cq2l_ros.nodes.policy_node import PolicyNode
    from cq2l_ros.resources import BUNDLED_BAG
    from cq2l_ros.robot.transitions import read_robot_bag

    # A policy trained on the bundled (lock-step) bag drives the robot through the mapping.
    first = trained_checkpoint(read_bag(BUNDLED_BAG, 4, 2).transitions, 1000, seed=5)
    # The policy and the robot exist (their publishers are in the graph) but do not run until the
    # recorder is subscribed to all three topics, as one starts `ros2 bag record` before driving:
    # it subscribes a topic only once a publisher of it is there, and would miss the first steps.
    # All three on a sim clock the test ticks only once the policy's answer to the newest state
    # and both are recorded: a run that does not depend on the machine's speed.
    node = PolicyNode(context=graph.context, parameter_overrides=params(
        mapping_file=MAPPING, checkpoint=str(first.save(tmp_path / "first.json")), use_sim_time=True))
    bridge = GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=2, rate_hz=100.0, use_sim_time=True, command_timeout=0.0))
    bag = tmp_path / "robot_bag"
    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(
        output=str(bag), topics=["joint_states", "cmd", "episode"], obs_dim=4, n_actions=2, use_sim_time=True)))
    # Also the latched episode 0 first: recorded after a state it would mark a reset inside episode 0.
    assert graph.spin_until(lambda: len(recorder.subscribed) == 3 and recorder.counts["/episode"] == 1 and all(
        s.get_publisher_count() > 0 for s in recorder.subscriptions if s.topic_name in recorder.subscribed))
    graph.add(node)
    graph.add(bridge)
    clock = SimClock(graph)

    def answered_and_recorded() -> bool:
        if bridge.state_stamp_ns is None:
            return True
        states = bridge.waiting_states + bridge.steps + bridge.episode - (bridge.resetting is not None)
        return (node.answered_stamp_ns == bridge.state_stamp_ns and bridge.commands == node.commands
                and recorder.counts["/cmd"] == node.commands and recorder.counts["/joint_states"] == states)

    clock.drive(bridge, lambda: min(bridge.joint_pub.get_subscription_count(),
                                    node.command.publisher.get_subscription_count()) >= 2,  # the policy or bridge, the recorder
                answered_and_recorded)
    # The robot stopped: the policy's watchdog sends the safe command once, and the log has it too.
    for _ in range(20):  # 0.2 s of sim time, twice the mapping's max_age
        clock.publish(10**7)
        graph.spin_for(0.01)
    assert graph.spin_until(lambda: node.safe["silent"] == 1, 5)
    summary = bridge.summary()
    # Every tick had its own answer: the policy played step by step (random play: about 22).
    assert summary["stale_command_ticks"] == 0, summary
    first_policy = GreedyPolicy(first)
    assert summary["returns"] == play_directly(lambda s: 2.0 * first_policy.act(np.asarray(s)) - 1.0, 2)
    assert summary["mean_return"] >= 50, summary["returns"]
    # A state may be dropped on the way (the policy reads the newest only), never answered unsafely.
    # (A machine stalled beyond max_age in the run gets the safe command then too: silent.)
    safe = sum(node.safe.values())
    assert node.commands > 0.8 * bridge.steps and safe == node.safe["silent"]
    assert graph.spin_until(lambda: recorder.counts["/cmd"] == node.commands + safe, 5)  # every command recorded
    recorder.on_shutdown()

    # The log through the mapping: one transition per step that had its own command.
    transitions, counts = read_robot_bag(bag, MAPPING)
    assert counts.skipped_total == 0 and counts.beyond_tolerance <= safe and counts.episodes == 2  # the safe command
    # Before the first command the start state is published every tick; a command can reach the
    # recorder before one of those repeats and so pair two of them (the robot had not moved yet).
    assert bridge.steps - summary["stale_command_ticks"] - 1 <= len(transitions)
    assert len(transitions) <= bridge.steps + summary["waiting_states"]
    extra = len(transitions) - bridge.steps
    if extra > 0:
        assert np.array_equal(transitions.obs[:extra], transitions.next_obs[:extra])
    assert np.all(transitions.rewards == 1.0) and np.all(np.isin(transitions.actions, [0, 1]))
    ended = [r < 200 for r in summary["returns"]]  # else truncated at 200 steps
    # A terminal step whose command reached the recorder only after the terminal state (a loaded
    # machine) has no command in the log: its pair is dropped (no_command), and the episode then
    # ends truncated at the reset if another one follows.
    lost = sum(ended) - counts.terminated
    assert 0 <= lost <= counts.no_command
    assert 0 <= counts.truncated - sum(not e for e in ended[:-1]) <= lost  # the log's last episode has no next one

    # Train on the bag itself (`cq2l train BAG --mapping`), serve the new model (as the trainer
    # does, on cq2l/policy_model), drive again.
    from std_msgs.msg import String

    from cq2l_ros.nodes.common import MODEL_QOS

    run = tmp_path / "run"
    assert main(["train", str(bag), "--mapping", MAPPING, "--env", "CartPole-v0", "--steps", "300", "--seed", "0",
                 "--eval-every", "0", "--select", "none", "--quiet", "--out", str(run)]) == 0
    assert counts.line() in capsys.readouterr().err  # the same transitions the mapping gave above
    second = Checkpoint.load(run / "checkpoint.json")
    publisher = graph.node("trainer").create_publisher(String, "cq2l/policy_model", MODEL_QOS)
    publisher.publish(String(data=second.to_json(include_training_state=False)))
    assert graph.spin_until(lambda: node.models_loaded == 2)
    readers_of_cmd, answered_before = node.command.publisher.get_subscription_count(), node.commands
    again = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", episodes=1, rate_hz=100.0, seed=1, use_sim_time=True, command_timeout=0.0)))
    clock.drive(again, lambda: again.joint_pub.get_subscription_count() == bridge.joint_pub.get_subscription_count()
                and node.command.publisher.get_subscription_count() == readers_of_cmd + 1,
                lambda: again.state_stamp_ns is None or (node.answered_stamp_ns == again.state_stamp_ns
                                                         and again.commands == node.commands - answered_before))
    result = again.summary()
    assert result["episodes"] == 1 and again.exit_code == 0 and result["stale_command_ticks"] == 0
    policy = GreedyPolicy(second)  # every step its own answer: the served model, step by step
    assert result["returns"] == play_directly(lambda s: 2.0 * policy.act(np.asarray(s)) - 1.0, 1, seed=1)


@pytest.mark.parametrize("env_id, joints", [("Acrobot-v1", ["shoulder", "elbow"]), ("MountainCar-v0", ["car"])])
def test_robot_bridge_plays_the_other_tasks_as_robots(graph, env_id, joints):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    driver = graph.node("driver")
    pub = driver.create_publisher(Float64, "cmd", COMMAND_QOS)
    states = []
    driver.create_subscription(JointState, "joint_states", lambda m: (states.append(m), pub.publish(Float64(data=1.0))),
                               SENSOR_QOS)
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        interface="robot", env_id=env_id, episodes=1, rate_hz=2000.0)))
    assert graph.spin_until(lambda: bridge.done.done(), 30)
    env = make_env(env_id)
    env.reset(seed=protocol.episode_seed(protocol.VALIDATION, 0, 0))
    assert list(states[0].name) == joints
    # Acrobot's state is (theta1, theta2, dtheta1, dtheta2), MountainCar's (position, velocity).
    np.testing.assert_allclose(list(states[0].position) + list(states[0].velocity), env.unwrapped.state)
    # One command, the same whatever tick applies it: the episode is the task played with it.
    assert bridge.summary()["returns"] == play_directly(lambda s: 1.0, 1, env_id)


def test_policy_survives_an_unexpected_error_on_a_mapped_topic(graph, tmp_path):
    from cq2l_ros.learners import Learner, make_config

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = policy_node(graph, checkpoint=str(ckpt))
    robot = Robot(graph)
    assert graph.spin_until(lambda: node.count_subscribers("cmd") > 0 and robot.pub.get_subscription_count() > 0)
    observation = node.mapping.observation

    def broken(messages):
        node.mapping.observation = observation  # once
        raise RuntimeError("a bug in a mapping path")

    node.mapping.observation = broken
    robot.pub.publish(joint_state(robot.node))
    assert graph.spin_until(lambda: node.callback_errors == 1, 5)
    robot.send(graph)  # the node is still serving
    assert node.commands == 1
