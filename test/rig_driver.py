"""A cart-pole robot driver written the way a robot vendor would, knowing nothing of the package.

Its interface (names the package uses nowhere else):

- ``/rig/state``: ``sensor_msgs/JointState``, joints ``trolley`` (position m, velocity m/s) and
  ``swing`` (angle rad, rate rad/s), stamped with the moment the tick that produced it took its command;
- ``/rig/force``: ``std_msgs/Float64`` in newtons, held until the next one (zero-order hold);
- ``/rig/score``: ``std_msgs/Float32``, 1.0 per step, published with every step;
- ``/rig/finished``: ``std_msgs/Bool``, published with every step, true on the episode's last;
- a failure (|angle| > 12 degrees or |position| > 2.4 m) or the 200th step (the time limit, also
  if it fails then) ends an episode;
  the driver then resets at once and publishes the next episode's first state at the same tick,
  never the state it failed in.

:func:`synthesize_log` plays it in pure Python with delivery latencies and jitter (what a recorder
beside the driver would log, in receive order) and the ground truth (the force each tick really
applied). ``python test/rig_driver.py driver|controller ...`` runs the driver, or an epsilon-random
PD controller answering each state, as ROS 2 nodes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

FORCE = 10.0
MAX_STEPS = 200
DT = 0.02  # integration step of one tick (simulated seconds, whatever the tick rate)
NAMES = ["trolley", "swing"]

MAPPING = {
    "observation": {"inputs": [{"topic": "/rig/state", "type": "sensor_msgs/msg/JointState",
                                "fields": ["position.trolley", "velocity.trolley", "position.swing",
                                           "velocity.swing"]}]},
    "command": {"topic": "/rig/force", "type": "std_msgs/msg/Float64",
                "actions": [{"data": -FORCE}, {"data": FORCE}], "safe": {"data": 0.0}},
    "reward": {"topic": "/rig/score", "type": "std_msgs/msg/Float32"},
    "episode": {"topic": "/rig/finished", "type": "std_msgs/msg/Bool", "final_state": "omitted",
                "max_steps": MAX_STEPS},
}


class CartPole:
    """Cart-pole physics (Euler, the classic constants), its own implementation."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.reset()

    def reset(self) -> None:
        self.state = self.rng.uniform(-0.05, 0.05, 4)
        self.steps = 0

    def step(self, force: float) -> tuple[bool, bool]:
        """Integrate one tick under ``force``; (failed, time limit reached)."""
        x, x_dot, theta, theta_dot = self.state
        cos, sin = math.cos(theta), math.sin(theta)
        temp = (force + 0.05 * theta_dot**2 * sin) / 1.1
        theta_acc = (9.8 * sin - cos * temp) / (0.5 * (4.0 / 3.0 - 0.1 * cos**2 / 1.1))
        x_acc = temp - 0.05 * theta_acc * cos / 1.1
        self.state = np.array([x + DT * x_dot, x_dot + DT * x_acc, theta + DT * theta_dot,
                               theta_dot + DT * theta_acc])
        self.steps += 1
        failed = abs(self.state[2]) > 12 * math.pi / 180 or abs(self.state[0]) > 2.4
        return failed, self.steps >= MAX_STEPS


def pd_force(state: np.ndarray, rng: np.random.Generator, epsilon: float) -> float:
    """An epsilon-random PD controller: mean episode length around 80 at epsilon 0.62 (about 195 at 0.3)."""
    if rng.random() < epsilon:
        return float(rng.choice([-FORCE, FORCE]))
    return FORCE if state[2] + 0.5 * state[3] + 0.05 * state[1] > 0 else -FORCE


@dataclass
class SyntheticLog:
    """Messages as a recorder logs them, and what the driver really did."""

    messages: list = field(default_factory=list)  # (topic, receive_ns, msg), in receive order
    truth: dict = field(default_factory=dict)  # state values -> action applied in the step from it
    episode_of: dict = field(default_factory=dict)  # state values -> episode index
    returns: list = field(default_factory=list)  # per finished episode, as the driver counts
    failures: int = 0
    truncations: int = 0


def key(values) -> tuple:
    """A published state's values as a dictionary key (float64 round-trips exactly)."""
    return tuple(float(v) for v in values)


def synthesize_log(rate_hz: float, episodes: int, seed: int = 0, epsilon: float = 0.5,
                   loaded: bool = True, echo: bool = False, effort: bool = False) -> SyntheticLog:
    """The driver at ``rate_hz`` ticks per second, an epsilon-PD controller answering each state,
    and a recorder, with latencies (ms): state to controller 0.2 + Exp(0.3), its compute 0.3 +
    Exp(0.5) (with ``loaded``: 15 % of answers a further Exp(3 * period / 5 ms), a busy machine),
    command to driver 0.15 + Exp(0.15), to the recorder that plus N(0, 0.05) (both subscribers
    of one publication; the recorder logs reception times), states to the recorder 0.1 +
    Exp(0.2), tick jitter N(0, 0.2). ``echo``: the driver also
    publishes the force it applied at each tick on ``/rig/applied`` (``Float64``); ``effort``: it
    reports it as the trolley's effort in each state.
    """
    from cq2l_ros.robot.mapping import new_message

    rng = np.random.default_rng(seed)
    ms = 1_000_000
    period = int(1e9 / rate_hz)
    robot = CartPole(rng)
    log = SyntheticLog()
    events = []
    commands: list[tuple[int, float]] = []  # (driver receive time, force), time-ordered when used
    t0 = 1_700_000_000 * 10**9
    episode, ret, tick = 0, 0.0, 0
    state_sent_ns = []

    def publish_state(stamp: int, applied: float = 0.0) -> int:
        values = robot.state.copy()
        msg = new_message("sensor_msgs/msg/JointState", {
            "header.stamp.sec": stamp // 10**9, "header.stamp.nanosec": stamp % 10**9, "name": NAMES,
            "position": [values[0], values[2]], "velocity": [values[1], values[3]],
            "effort": [applied if effort else 0.0, 0.0]})
        recv = stamp + int((0.1 + rng.exponential(0.2)) * ms)
        events.append((recv, 0, "/rig/state", msg))
        log.episode_of[key(values)] = episode
        # The controller answers it.
        delay = 0.2 + rng.exponential(0.3) + 0.3 + rng.exponential(0.5)
        if loaded and rng.random() < 0.15:
            delay += rng.exponential(3 * period / (5 * ms))
        sent = stamp + int(delay * ms)
        force = pd_force(values, rng, epsilon)
        driver = sent + int((0.15 + rng.exponential(0.15)) * ms)
        recorder = driver + int(rng.normal(0, 0.05) * ms)
        commands.append((driver, force))
        events.append((recorder, 3, "/rig/force", new_message("std_msgs/msg/Float64", {"data": force})))
        state_sent_ns.append(stamp)
        return recv

    publish_state(t0)
    last_key = key(robot.state)
    while episode < episodes:
        tick += 1
        stamp = t0 + tick * period + int(rng.normal(0, 0.2) * ms)
        held = [(t, f) for t, f in commands if t < stamp]
        force = max(held)[1] if held else 0.0  # the newest received
        commands = [(t, f) for t, f in commands if t >= stamp] + ([max(held)] if held else [])
        log.truth[last_key] = int(force > 0)
        failed, limit = robot.step(force)
        ret += 1.0
        end = failed or limit
        if end:
            log.returns.append(ret)
            log.failures += int(failed and not limit)
            log.truncations += int(limit)
            episode, ret = episode + 1, 0.0
            robot.reset()
        recv = publish_state(stamp, force)  # the next state: this episode's, or after a reset the next one's first
        last_key = key(robot.state)
        if echo:
            events.append((recv + int(rng.uniform(0.01, 0.1) * ms), 1, "/rig/applied",
                           new_message("std_msgs/msg/Float64", {"data": force})))
        events.append((recv + int(rng.uniform(0.01, 0.1) * ms), 1, "/rig/score",
                       new_message("std_msgs/msg/Float32", {"data": 1.0})))
        events.append((recv + int(rng.uniform(0.02, 0.15) * ms), 2, "/rig/finished",
                       new_message("std_msgs/msg/Bool", {"data": end})))
    events.sort(key=lambda e: (e[0], e[1]))
    log.messages = [(topic, recv, msg) for recv, _, topic, msg in events]
    return log


def wrong_labels(transitions, truth: dict) -> tuple[int, int]:
    """(wrong, compared): transitions whose action is not the one the driver applied from their state."""
    wrong = compared = 0
    for obs, action in zip(transitions.obs, transitions.actions):
        applied = truth.get(key(obs))
        if applied is not None:
            compared += 1
            wrong += int(applied != int(action))
    return wrong, compared


# ---- as ROS 2 nodes ---------------------------------------------------------------------------


def run_driver(rate_hz: float, episodes: int, truth_file: str, seed: int, echo: bool = False) -> None:
    """The driver as a node; at the end writes the ground truth (as :class:`SyntheticLog`) to JSON.
    ``echo``: it also publishes the force each tick applied on ``/rig/applied``.
    """
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float32, Float64

    rclpy.init()
    node = rclpy.create_node("rig_driver")
    robot = CartPole(np.random.default_rng(seed))
    state_pub = node.create_publisher(JointState, "/rig/state", 10)
    score_pub = node.create_publisher(Float32, "/rig/score", 10)
    end_pub = node.create_publisher(Bool, "/rig/finished", 10)
    held = {"force": None}
    applied_pub = node.create_publisher(Float64, "/rig/applied", 10) if echo else None
    commands = node.create_subscription(Float64, "/rig/force", lambda m: held.__setitem__("force", float(m.data)), 10)

    def take_commands() -> None:
        """What came in since the callback last ran: a driver reads its input buffer at the tick (an
        executor runs a due timer before waiting messages)."""
        while True:
            with commands.handle:
                taken = commands.handle.take_message(commands.msg_type, commands.raw)
            if taken is None:
                return
            held["force"] = float(taken[0].data)
    truth: dict = {"truth": [], "returns": [], "failures": 0, "truncations": 0, "ticks": 0}
    status = {"episode": 0, "ret": 0.0, "last": None}

    def publish(stamp) -> None:
        msg = JointState(name=NAMES, position=[float(robot.state[0]), float(robot.state[2])],
                         velocity=[float(robot.state[1]), float(robot.state[3])], effort=[0.0, 0.0])
        msg.header.stamp = stamp
        state_pub.publish(msg)
        status["last"] = key(robot.state)

    def tick() -> None:
        take_commands()
        # The tick's stamp is the moment it took its commands, not the end of integrating: a
        # preemption in between must not move the stamp past commands this tick did not take.
        stamp = node.get_clock().now().to_msg()
        if held["force"] is None:  # waiting for the controller: the start state again
            publish(stamp)
            return
        if status["episode"] >= episodes:
            return
        force = held["force"]
        truth["truth"].append([list(status["last"]), int(force > 0)])
        truth["ticks"] += 1
        failed, limit = robot.step(force)
        status["ret"] += 1.0
        if failed or limit:
            truth["returns"].append(status["ret"])
            truth["failures"] += int(failed and not limit)
            truth["truncations"] += int(limit)
            status["episode"] += 1
            status["ret"] = 0.0
            robot.reset()
        publish(stamp)
        if applied_pub is not None:
            applied_pub.publish(Float64(data=force))
        score_pub.publish(Float32(data=1.0))
        end_pub.publish(Bool(data=bool(failed or limit)))
        if status["episode"] >= episodes:
            # Whole or not at all: a reader waits for the file, and a stop may come mid-write.
            with open(truth_file + ".partial", "w") as out:
                json.dump(truth, out)
            os.replace(truth_file + ".partial", truth_file)

    node.create_timer(1.0 / rate_hz, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def run_controller(epsilon: float, seed: int, subscribers: int = 1) -> None:
    """The epsilon-random PD controller as a node: one force answer per state, once ``subscribers``
    listen to its force.
    """
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    rclpy.init()
    node = rclpy.create_node("rig_controller")
    rng = np.random.default_rng(seed)
    pub = node.create_publisher(Float64, "/rig/force", 10)

    def answer(msg: JointState) -> None:
        if pub.get_subscription_count() < subscribers:  # until the driver and a recorder both listen
            return
        state = np.array([msg.position[0], msg.velocity[0], msg.position[1], msg.velocity[1]])
        pub.publish(Float64(data=pd_force(state, rng, epsilon)))

    node.create_subscription(JointState, "/rig/state", answer, 10)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def replayed_actions(transitions) -> np.ndarray:
    """The CartPole-v0 action that takes each transition's state to its next state (-1: neither does)."""
    import gymnasium as gym

    env = gym.make("CartPole-v0").unwrapped
    env.reset(seed=0)
    out = np.full(len(transitions), -1)
    for i, (obs, nxt) in enumerate(zip(transitions.obs, transitions.next_obs)):
        for action in (0, 1):
            env.state = np.array(obs, dtype=np.float64)
            env.step(action)
            if np.allclose(env.state, nxt, atol=1e-9):
                out[i] = action
                break
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("role", choices=("driver", "controller"))
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--truth", default="truth.json")
    parser.add_argument("--epsilon", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--echo", action="store_true", help="driver: publish the applied force on /rig/applied")
    parser.add_argument("--subscribers", type=int, default=1, help="controller: answer once this many listen")
    args = parser.parse_args()
    if args.role == "driver":
        run_driver(args.rate, args.episodes, args.truth, args.seed, args.echo)
    else:
        run_controller(args.epsilon, args.seed, args.subscribers)
