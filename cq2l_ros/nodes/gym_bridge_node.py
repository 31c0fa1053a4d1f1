"""gym_bridge_node: plays a gymnasium task through the policy over DDS.

Two interfaces (parameter ``interface``):

- ``lockstep`` (the default): publishes ``observation``, waits for ``action``, steps the
  environment, and publishes every transition on ``cq2l/transitions``.
- ``robot``: the task as a simulated robot with a driver's interface. A timer at ``rate_hz``
  (default: the task's own time step, 50 Hz for CartPole) applies the newest command received
  on ``cmd`` (``std_msgs/msg/Float64`` ``data``, ``geometry_msgs/msg/Twist`` / ``TwistStamped``
  ``linear.x``, or ``std_msgs/msg/Float64MultiArray`` ``data[0]``, by ``command_type``), steps
  the task and publishes the state as ``sensor_msgs/msg/JointState`` on ``joint_states``,
  stamped by the node clock, then the step's reward (``std_msgs/msg/Float32``) on ``reward`` and
  whether it ended the episode (``std_msgs/msg/Bool``, true on its last step, terminal or the
  time limit) on ``episode_end``: a driver that reports both, published with every step and never
  with a state no step produced (a start state, the start state while waiting). The robot does
  not wait for anyone: a tick with no command newer than the last tick holds the last one and
  counts as a stale-command tick; after ``command_timeout`` seconds with no command at all it
  applies the safe command (no push, 0) instead, as ``ros2_control``-style drivers do, each such
  tick counted (``command_timeout_ticks``). The state that ends an episode is published (as a robot's
  log would show it); the next tick resets the task and publishes the episode number
  (``std_msgs/msg/UInt32``, latched) on ``episode``, and the one after publishes the new start
  state; neither applies a command. Before the first command the robot publishes its start
  state at each tick and waits, up to ``startup_timeout``.

  ========== ===================================== ====================================
  task       joints (position, velocity)           command u (clipped to [-1, 1])
  ========== ===================================== ====================================
  CartPole   ``cart`` (x, x_dot), ``pole``          push of u x 10 N (the task's force):
             (theta, theta_dot)                     -1 / +1 are the two gym actions,
                                                    0 no push
  Acrobot    ``shoulder`` (theta1, dtheta1),        torque: nearest of -1, 0, +1
             ``elbow`` (theta2, dtheta2)            (the gym actions 0, 1, 2)
  MountainCar ``car`` (position, velocity)          push: nearest of -1, 0, +1
  ========== ===================================== ====================================

  Each state's ``effort`` reports what the tick that produced it applied, on the actuated joint
  (CartPole ``cart``: the push in N, u x 10; Acrobot ``elbow``: the torque, -1, 0 or +1;
  MountainCar ``car``: the push, -1, 0 or +1), zero on the others and on a start state, as
  ``ros2_control`` drivers report the commanded effort: the ground truth of a log's action
  labels (map it as ``command.applied``). ``command_latency`` and ``command_jitter`` hold each
  received command back by that latency plus a uniform jitter before the driver may apply it
  (the newest released command is held), to test a log's labels against a slow link. Each tick
  first takes the commands that reached the node since its callback last ran.

  The control-loop latency is the node-clock time from the stamp of the state a command
  answers to the command's arrival: the command's own header stamp when it has one (an
  answer stamped with its observation), else the newest state published.

Both publish each episode's return on ``episode_return``. At the end: a summary (mean/std
return, latency percentiles, missing, late and discarded answers in lockstep; stale-command
and command-timeout ticks in robot mode) in the log, ``/diagnostics`` and optionally a JSON file; then the node
exits. Reset seeds are the protocol's ``split`` episodes (validation by default) of ``seed``.

The rest of this docstring is about the lockstep interface.

Pairing answers with observations. An ``Int32`` answer names no observation, so pairing is
correct by construction, given that each observation message gets at most one answer (one
policy at a time) and that an answer comes within ``timeout + grace`` seconds or never:

1. At most one copy of an observation awaits an answer. A copy is re-sent only when
   ``timeout + grace`` have passed without an answer (counted in ``missing_answers``), that
   is when it can no longer be answered; an answer that comes before (after ``timeout``:
   counted in ``late_answers``) answers the one copy in flight, so it is applied to it.
2. After an observation that was re-sent is answered, the next one is held back until each
   of its copies is answered or no answer has come for ``grace`` seconds; what comes meanwhile
   answers the observation already stepped and is discarded (``discarded_answers``). So even
   an answer beyond the bound, arriving after the re-send, is paired right if it comes
   within ``grace`` of the other copy's answer (a stalled policy answering its backlog).
3. A time-based decision (re-send, end of settling) is taken only if it was due on the
   previous timer tick too with no answer taken since: the executor takes what arrived by
   then first, so a stall of the bridge itself cannot make a timely answer look missing.

So when an observation is sent, no copy of an earlier one can still be answered, and an
answer that comes is the policy's answer to the observation it is applied to. A lost answer
costs ``timeout + grace`` and then at most ``grace``; a restarted policy loses the copies
sent while it was away, each counted as missing. No scheme can do without a bound on
lateness: a lost answer and an arbitrarily late one look the same. The start is no special
case: copies sent before the policy answers at all are not counted as missing, and the
bridge gives up after ``startup_timeout``.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import Bool, Float32, Float32MultiArray, Int32, UInt32

from cq2l_ros import protocol
from cq2l_ros.checkpoint import write_atomic
from cq2l_ros.data.codec import serialize_float32_multiarray_cdr
from cq2l_ros.envs import ENVS, env_spec
from cq2l_ros.evaluation import make_env
from cq2l_ros.nodes.common import (
    ACTION_TOPIC,
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    IO_QOS,
    OBSERVATION_TOPIC,
    TRANSITIONS_QOS,
    TRANSITIONS_TOPIC,
    WARN_THROTTLE,
    Param,
    ThrottledLog,
    declare_parameters,
    diagnostic_array,
    float_array_msg,
    run,
)
from cq2l_ros.nodes.robot_io import COMMAND_QOS, message_type, now_ns, set_stamp, stamp_of

MODES = ("greedy", "random", "epsilon")
INTERFACES = ("lockstep", "robot")
#: Robot mode's command types: each carries the command in ``data``, ``linear.x`` or ``data[0]``.
COMMAND_TYPES = ("std_msgs/msg/Float64", "geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped",
                 "std_msgs/msg/Float64MultiArray")
#: Longest wait for an answer (``timeout``, ``grace``) or for a first one (``startup_timeout``).
MAX_WAIT = 3600.0
JOINT_STATES_TOPIC = "joint_states"
COMMAND_TOPIC = "cmd"
EPISODE_TOPIC = "episode"
#: Per-step reports of the robot: the step's reward and whether it was the episode's last.
REWARD_TOPIC = "reward"
EPISODE_END_TOPIC = "episode_end"
#: What the robot applies when its commands stop (command_timeout): no push, no torque.
SAFE_COMMAND = 0.0
#: The episode number: latched, so a recorder or policy that starts later knows the episode.
EPISODE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


class SimulatedRobot:
    """A gymnasium classic-control task seen as a robot: named joints and a command in [-1, 1].

    ``joints()`` gives (names, positions, velocities) of the task's physical state (the
    unwrapped environment's ``state``, in its units); ``action(u)`` turns a command into the
    gym action, setting CartPole's push force to ``|u|`` of the task's (10 N).
    """

    #: env id -> joint names, and the indices of each joint's position and velocity in ``state``.
    JOINTS = {
        "CartPole-v0": (("cart", "pole"), (0, 2), (1, 3)),
        "Acrobot-v1": (("shoulder", "elbow"), (0, 1), (2, 3)),
        "MountainCar-v0": (("car",), (0,), (1,)),
    }

    def __init__(self, env_id: str, env) -> None:
        self.env_id, self.env = env_id, env
        self.names, self._pos, self._vel = self.JOINTS[env_id]
        self._force = float(env.unwrapped.force_mag) if env_id == "CartPole-v0" else None

    def joints(self) -> tuple[tuple[str, ...], list[float], list[float]]:
        """Joint names, positions and velocities now."""
        state = [float(v) for v in self.env.unwrapped.state]
        return self.names, [state[i] for i in self._pos], [state[i] for i in self._vel]

    #: env id -> the actuated joint and the effort per unit of command.
    ACTUATED = {"CartPole-v0": (0, None), "Acrobot-v1": (1, 1.0), "MountainCar-v0": (0, 1.0)}

    def effort(self, command: float | None) -> list[float]:
        """Each joint's effort when ``command`` is applied (None: nothing applied, all zero)."""
        out = [0.0] * len(self.names)
        if command is not None:
            joint, unit = self.ACTUATED[self.env_id]
            u = min(1.0, max(-1.0, command)) if command == command else 0.0
            out[joint] = u * self._force if unit is None else float(round(u)) * unit
        return out

    def action(self, command: float) -> int:
        """The gym action applying ``command`` (clipped to [-1, 1]; NaN is no push)."""
        u = min(1.0, max(-1.0, command)) if command == command else 0.0
        if self._force is not None:  # CartPole: a push of u times the task's force
            self.env.unwrapped.force_mag = self._force * abs(u)
            return int(u > 0)
        return int(round(u)) + 1  # Acrobot, MountainCar: actions 0, 1, 2 are -1, 0, +1


class GymBridgeNode(Node):
    """A state machine driven by answers and a timeout timer; never blocks the executor."""

    #: ``timeout`` and ``grace`` stay read-only: the pairing above needs the bound on lateness
    #: to hold for every copy in flight, and a lowered bound would not for copies already sent.
    PARAMETERS = (
        Param("env_id", "CartPole-v0", f"environment: one of {', '.join(ENVS)}"),
        Param("episodes", 10, "episodes to play", minimum=1, maximum=protocol.MAX_EPISODES, attribute="episodes"),
        Param("mode", "greedy", "greedy (policy), random, or epsilon (epsilon-greedy over it)", choices=MODES,
              attribute="mode"),
        Param("epsilon", 0.1, "random-action probability in epsilon mode", minimum=0.0, maximum=1.0, live=True,
              attribute="epsilon"),
        Param("timeout", 1.0, "seconds after which an answer counts as late", minimum=0.001, maximum=MAX_WAIT,
              attribute="timeout"),
        Param("grace", 1.0, "further seconds a late answer is waited for before the observation is re-sent; "
              "also the quiet time that settles a re-sent one", minimum=0.001, maximum=MAX_WAIT, attribute="grace"),
        Param("startup_timeout", 60.0, "seconds to wait for a first answer", minimum=0.1, maximum=MAX_WAIT,
              attribute="startup_timeout"),
        Param("seed", 0, "seed of the episodes (validation reset seeds) and of random actions", minimum=0,
              maximum=protocol.MAX_RUN_SEEDS - 1),
        Param("publish_transitions", True, "publish transitions on cq2l/transitions", attribute="publish_transitions"),
        Param("summary_file", "", "write the summary as JSON here ('' = don't)", attribute="summary_file"),
        Param("split", protocol.VALIDATION, f"the protocol's reset seeds to play: {' or '.join(protocol.SPLITS)}",
              choices=tuple(protocol.SPLITS), attribute="split"),
        Param("interface", "lockstep", "lockstep (observation -> action -> step) or robot (joint_states at "
              "rate_hz, commands on cmd)", choices=INTERFACES, attribute="interface"),
        Param("rate_hz", 0.0, "robot interface: ticks per second (0 = the task's own time step, real time)",
              minimum=0.0, maximum=100_000.0, attribute="rate_hz"),
        Param("command_type", COMMAND_TYPES[0], f"robot interface: type of the cmd topic, one of "
              f"{', '.join(COMMAND_TYPES)}", choices=COMMAND_TYPES, attribute="command_type"),
        Param("command_timeout", 0.5, "robot interface: seconds without a command after which the robot applies "
              "the safe command (0, no push) until the next one comes (0 = hold the last command forever)",
              minimum=0.0, maximum=3600.0, attribute="command_timeout"),
        Param("command_latency", 0.0, "robot interface: seconds a received command is held back before the "
              "robot may apply it", minimum=0.0, maximum=10.0, attribute="command_latency"),
        Param("command_jitter", 0.0, "robot interface: a further uniform random delay of each command, up to "
              "this many seconds", minimum=0.0, maximum=10.0, attribute="command_jitter"),
        WARN_THROTTLE,
    )

    def __init__(self, **kwargs) -> None:
        super().__init__("gym_bridge_node", **kwargs)
        #: Repeated warnings, at most one per kind per ``warn_throttle``.
        self.log = ThrottledLog(self.get_logger(), lambda: self.warn_period)
        values = declare_parameters(self, self.PARAMETERS)
        env_id, seed = values["env_id"], values["seed"]
        if env_id not in ENVS:
            raise ValueError(f"parameter env_id: unknown environment {env_id!r}; known: {', '.join(ENVS)}")
        if self.mode not in MODES:
            raise ValueError(f"parameter mode: must be one of {MODES}, got {self.mode!r}")
        if self.split not in protocol.SPLITS:
            raise ValueError(f"parameter split: must be one of {protocol.SPLITS}, got {self.split!r}")
        if self.interface not in INTERFACES:
            raise ValueError(f"parameter interface: must be one of {INTERFACES}, got {self.interface!r}")
        if self.interface == "robot" and self.mode != "greedy":
            raise ValueError(f"parameter mode: {self.mode!r} applies to the lockstep interface only; a robot "
                             "applies the commands it gets")
        if self.command_type not in COMMAND_TYPES:
            raise ValueError(f"parameter command_type: must be one of {', '.join(COMMAND_TYPES)}, "
                             f"got {self.command_type!r}")
        self.env_id, self.spec = env_id, env_spec(env_id)
        self.env = make_env(env_id)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.done = Future()
        self.exit_code = 0
        if self.interface == "robot":
            self._start_robot()
            return

        self.obs_pub = self.create_publisher(Float32MultiArray, OBSERVATION_TOPIC, IO_QOS)
        self.transitions_pub = self.create_publisher(Float32MultiArray, TRANSITIONS_TOPIC, TRANSITIONS_QOS)
        self.return_pub = self.create_publisher(Float32, "episode_return", IO_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.create_subscription(Int32, ACTION_TOPIC, self.on_action, IO_QOS)

        self.returns: list[float] = []
        self.latencies: list[float] = []
        self.answers = 0  # answers applied
        self.missing = 0  # copies re-sent because no answer came within timeout + grace
        self.late = 0  # answers applied that came after timeout (within the grace)
        self.discarded = 0  # answers to an observation already stepped, after the first (see above)
        self.answered_any = False
        self.steps = 0
        self.episode = 0
        self.episode_return = 0.0
        self.obs = None
        self.copies = 0  # copies of the pending observation sent ...
        self.copies_answered = 0  # ... and answers to them received
        self.sent_at = 0.0  # when the newest copy went out
        self.last_answer_at = 0.0
        self.due = False  # a re-send or the end of settling was due at the last tick
        self.started = time.monotonic()
        # waiting: a copy of self.obs is in flight; settling: self.obs was stepped after a
        # re-send, and the next observation waits for the channel to be quiet.
        self.state = "waiting"
        self._reset()
        self.create_timer(0.005, self.on_timer)
        self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(f"bridge: {self.episodes} episodes of {env_id}, mode {self.mode}")
        if self.mode == "random":
            self.create_timer(0.0, self._random_step)
        else:
            self._send(new=True)

    # ---- environment ---------------------------------------------------------------------

    def _reset(self) -> None:
        # The protocol's validation episodes by default: what cq2l train evaluates on.
        obs, _ = self.env.reset(seed=protocol.episode_seed(self.split, self.seed, self.episode))
        self.obs = np.asarray(obs, dtype=np.float64)
        self.episode_return = 0.0

    def _send(self, new: bool) -> None:
        """Send a copy of the pending observation (``new``: the first copy of a new one)."""
        if new:
            self.copies = self.copies_answered = 0
        self.copies += 1
        self.state, self.due = "waiting", False
        self.sent_at = time.monotonic()
        self.obs_pub.publish(float_array_msg(self.obs, "observation"))

    def _step(self, action: int) -> None:
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.steps += 1
        self.episode_return += float(reward)
        if self.publish_transitions:
            row = np.concatenate([self.obs, [action, reward], next_obs, [terminated, truncated]])
            self.transitions_pub.publish(serialize_float32_multiarray_cdr(row[None]))
        self.obs = np.asarray(next_obs, dtype=np.float64)
        if (terminated or truncated) and self._end_episode():
            self._reset()

    def _random_step(self) -> None:
        if self.state != "finished":
            self._step(int(self.rng.integers(self.spec.n_actions)))

    # ---- answers ----------------------------------------------------------------------------

    def on_action(self, msg: Int32) -> None:
        """Apply the answer to the pending observation, or discard it while settling."""
        if self.mode == "random" or self.state == "finished":
            return
        now = time.monotonic()
        self.last_answer_at = now
        self.copies_answered += 1
        self.due = False
        if self.state == "settling":
            if self.answers > 1:  # a policy that just came up answers the start-up copies at once
                self.discarded += 1
                self.log.warning("discarded", f"discarded an answer to an observation already re-sent and answered: "
                                 f"an answer took longer than timeout + grace ({self.timeout + self.grace:g}s)")
            if self.copies_answered >= self.copies:
                self._send(new=True)
            return
        self.answered_any = True
        action = int(msg.data)
        if not 0 <= action < self.spec.n_actions:
            self.log.warning("action out of range", f"action {action} out of range; counted as missing")
            self.missing += 1
            self._send(new=False)  # the copy in flight is answered: a new copy is the only one
            return
        self.answers += 1
        if self.copies == 1:  # which copy an answer belongs to is known only when there was one
            self.latencies.append(now - self.sent_at)
        if now - self.sent_at > self.timeout:
            self.late += 1
        if self.mode == "epsilon" and self.rng.random() < self.epsilon:
            action = int(self.rng.integers(self.spec.n_actions))
        self._step(action)
        if self.state == "finished":
            return
        if self.copies_answered >= self.copies:  # every copy answered: none can still come
            self._send(new=True)
        else:
            self.state = "settling"

    def on_timer(self) -> None:
        """Start-up limit, re-sends and the end of settling."""
        if self.mode == "random" or self.state == "finished":
            return
        now = time.monotonic()
        if not self.answered_any and now - self.started > self.startup_timeout:
            self.get_logger().error(f"no answer from a policy on '{ACTION_TOPIC}' in {self.startup_timeout:.0f}s")
            self.exit_code = 1
            self.finish()
            return
        if self.state == "settling":
            due = now - self.last_answer_at >= self.grace
        else:
            due = now - self.sent_at > self.timeout + self.grace
        # Act only when it was due on the previous tick too, with no answer taken since: the
        # executor takes what arrived by that tick before this one, so a stall of this process
        # cannot make an answer that came in time look missing.
        self.due, act = due, due and self.due
        if not act:
            return
        if self.state == "settling":
            self._send(new=True)
            return
        if self.answered_any:  # before the first answer the policy is not there yet
            self.missing += 1
            self.log.warning("missing", f"no action within timeout + grace ({self.timeout + self.grace:g}s); "
                             f"re-sending (missing: {self.missing})")
        self._send(new=False)

    # ---- robot interface ---------------------------------------------------------------------

    def _start_robot(self) -> None:
        from sensor_msgs.msg import JointState

        self.robot = SimulatedRobot(self.env_id, self.env)
        self.rate = self.rate_hz or task_rate_hz(self.env)
        self.joint_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, COMMAND_QOS)
        self.episode_pub = self.create_publisher(UInt32, EPISODE_TOPIC, EPISODE_QOS)
        self.reward_pub = self.create_publisher(Float32, REWARD_TOPIC, COMMAND_QOS)
        self.episode_end_pub = self.create_publisher(Bool, EPISODE_END_TOPIC, COMMAND_QOS)
        self.return_pub = self.create_publisher(Float32, "episode_return", IO_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.command_sub = self.create_subscription(message_type(self.command_type), COMMAND_TOPIC, self.on_command,
                                                    COMMAND_QOS)
        self.joint_msg = JointState(name=list(self.robot.names))
        self.returns, self.latencies = [], []
        self.steps = self.episode = self.ticks = 0
        self.stale = 0  # ticks that held the last command: none newer had come since the previous tick
        # The start state published again at each tick until a first command comes: a log may pair
        # two of them with a command that reached the recorder before the bridge's next tick.
        self.waiting_states = 0
        self.stale_per_episode: list[int] = []
        self.episode_stale = 0
        self.commands = self.rejected_commands = 0
        self.command: float | None = None  # the newest command; None until one comes
        self.command_at = 0.0  # monotonic time the newest command came
        self.timeout_ticks = 0  # ticks that applied the safe command: no command for command_timeout
        self.delayed: list[tuple[float, float]] = []  # (monotonic release time, command) on their way
        self.command_seq = self.applied_seq = 0  # commands received / the one the last tick applied
        self.state_stamp_ns: int | None = None  # stamp of the newest state published
        self.resetting: str | None = None  # after a terminal state: "reset", then "start"
        self.started = time.monotonic()
        self.state = "waiting"  # for a first command; then "running"
        self._reset()
        self.episode_pub.publish(UInt32(data=0))
        self.create_timer(1.0 / self.rate, self.on_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(f"robot: {self.episodes} episodes of {self.env_id} at {self.rate:g} Hz; "
                               f"{JOINT_STATES_TOPIC} out, {self.command_type} on {COMMAND_TOPIC} in")

    def _publish_joints(self, applied: float | None = None) -> None:
        _, self.joint_msg.position, self.joint_msg.velocity = self.robot.joints()
        self.joint_msg.effort = self.robot.effort(applied)
        self.state_stamp_ns = now_ns(self)
        set_stamp(self.joint_msg, self.state_stamp_ns)
        self.joint_pub.publish(self.joint_msg)

    def on_command(self, msg) -> None:
        """Keep the newest command (applied at the next tick) and its control-loop latency."""
        if self.state == "finished":
            return
        value = command_value(msg)
        if value is None:
            self.rejected_commands += 1
            self.log.warning("command empty", "command ignored: an empty data array")
            return
        if not math.isfinite(value):
            self.rejected_commands += 1
            self.log.warning("command not finite", f"command {value} ignored: not finite")
            return
        answered = stamp_of(msg)
        answered = answered if answered is not None else self.state_stamp_ns
        if answered is not None:
            self.latencies.append((now_ns(self) - answered) * 1e-9)
        self.commands += 1
        if self.command_latency or self.command_jitter:  # a slow link: it reaches the robot later
            delay = self.command_latency + float(self.rng.uniform(0.0, self.command_jitter))
            self.delayed.append((time.monotonic() + delay, value))
            return
        self.command, self.command_seq = value, self.command_seq + 1
        self.command_at = time.monotonic()

    def _take_commands(self) -> None:
        """Commands that reached the node but whose callback has not run yet: a driver reads its
        input at the tick (an executor runs a due timer before waiting messages), so the tick holds
        the newest command received before it, as a log's receive times say.
        """
        sub = self.command_sub
        while True:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return
            self.on_command(taken[0])

    def _release_commands(self) -> None:
        """Commands whose delay has passed reach the robot; the one released last is held."""
        now = time.monotonic()
        released = [c for c in self.delayed if c[0] <= now]
        if released:
            self.delayed = [c for c in self.delayed if c[0] > now]
            self.command, self.command_seq = max(released)[1], self.command_seq + len(released)
            self.command_at = now

    def on_tick(self) -> None:
        """One control period: apply the newest command, step, publish the state."""
        if self.state == "finished":
            return
        self._take_commands()
        if self.delayed:
            self._release_commands()
        if self.command is None:
            if time.monotonic() - self.started > self.startup_timeout:
                self.get_logger().error(f"no command on '{COMMAND_TOPIC}' in {self.startup_timeout:.0f}s")
                self.exit_code = 1
                self.finish()
                return
            self._publish_joints()  # the start state, until a driver answers it
            self.waiting_states += 1
            return
        self.state = "running"
        self.ticks += 1
        if self.resetting is not None:  # two ticks after an episode: reset, then the start state
            # A tick apart, so a log orders the episode change between the two episodes' states.
            self.applied_seq = self.command_seq  # what came meanwhile answered the terminal state
            if self.resetting == "reset":
                self._reset()
                self.episode_pub.publish(UInt32(data=self.episode))
                self.resetting = "start"
            else:
                self._publish_joints()
                self.resetting = None
            return
        if self.command_seq == self.applied_seq:
            self.stale += 1
            self.episode_stale += 1
        self.applied_seq = self.command_seq
        command = self.command
        silent = time.monotonic() - self.command_at
        if self.command_timeout and silent > self.command_timeout:  # the driver's own watchdog
            command = SAFE_COMMAND
            self.timeout_ticks += 1
            self.log.warning("command timeout", f"no command for {silent:.3f}s (command_timeout "
                             f"{self.command_timeout:g}s): applying the safe command")
        _, reward, terminated, truncated, _ = self.env.step(self.robot.action(command))
        self.steps += 1
        self.episode_return += float(reward)
        self._publish_joints(command)
        # The step's reports go out after its state, as a driver publishes them with it.
        self.reward_pub.publish(Float32(data=float(reward)))
        self.episode_end_pub.publish(Bool(data=bool(terminated or truncated)))
        if terminated or truncated:
            self.stale_per_episode.append(self.episode_stale)
            self.episode_stale = 0
            if self._end_episode():
                self.resetting = "reset"

    def _end_episode(self) -> bool:
        """Record, publish and log the return of the episode just ended; finish after the last
        one. Whether another episode follows (both interfaces then reset, each its own way).
        """
        self.returns.append(self.episode_return)
        self.return_pub.publish(Float32(data=self.episode_return))
        self.get_logger().info(f"episode {self.episode + 1}/{self.episodes}: return {self.episode_return:.1f}")
        self.episode += 1
        if self.episode >= self.episodes:
            self.finish()
            return False
        return True

    # ---- summary -------------------------------------------------------------------------

    def summary(self) -> dict:
        """Returns, latencies, and missing, late and discarded answers (lockstep) or stale-command
        ticks (robot) so far.
        """
        lat = np.array(self.latencies) * 1e3
        pct = {f"latency_p{p}_ms": float(np.percentile(lat, p)) if lat.size else float("nan") for p in (50, 90, 99)}
        if self.interface == "robot":
            return {
                "env_id": self.env_id, "interface": "robot", "split": self.split, "rate_hz": self.rate,
                "command_type": self.command_type, "episodes": len(self.returns), "steps": self.steps,
                "ticks": self.ticks, "mean_return": float(np.mean(self.returns)) if self.returns else float("nan"),
                "std_return": float(np.std(self.returns)) if self.returns else float("nan"),
                "returns": self.returns, "stale_command_ticks": self.stale, "waiting_states": self.waiting_states,
                "stale_ticks_per_episode": self.stale_per_episode, "commands": self.commands,
                "rejected_commands": self.rejected_commands, "command_timeout_ticks": self.timeout_ticks, **pct,
                "latency_max_ms": float(lat.max()) if lat.size else float("nan"),
            }
        return {
            "env_id": self.env_id, "mode": self.mode, "episodes": len(self.returns), "steps": self.steps,
            "mean_return": float(np.mean(self.returns)) if self.returns else float("nan"),
            "std_return": float(np.std(self.returns)) if self.returns else float("nan"),
            "returns": self.returns, "missing_answers": self.missing, "late_answers": self.late,
            "discarded_answers": self.discarded, **pct,
            "latency_max_ms": float(lat.max()) if lat.size else float("nan"), "answers": self.answers,
        }

    def finish(self) -> None:
        """Log, publish and write the summary; complete ``done``."""
        if self.state == "finished":
            return
        self.state = "finished"
        summary = self.summary()
        counted = (f"stale-command ticks {summary['stale_command_ticks']} of {summary['ticks']}"
                   if self.interface == "robot" else f"missing answers {summary['missing_answers']}")
        self.get_logger().info(
            f"summary: mean return {summary['mean_return']:.1f} +- {summary['std_return']:.1f} over "
            f"{summary['episodes']} episodes; {'control-loop' if self.interface == 'robot' else 'action'} latency "
            f"p50 {summary['latency_p50_ms']:.3f} ms, p99 {summary['latency_p99_ms']:.3f} ms; {counted}"
        )
        self.publish_diagnostics()
        if self.summary_file:
            write_atomic(self.summary_file, json.dumps(summary, indent=2))
        self.env.close()
        self.done.set_result(summary)

    def publish_diagnostics(self) -> None:
        """Progress and the running summary."""
        s = self.summary()
        values = {k: v for k, v in s.items() if k not in ("returns", "stale_ticks_per_episode")}
        level = DiagnosticStatus.OK if s.get("missing_answers", 0) == 0 else DiagnosticStatus.WARN
        self.diag_pub.publish(diagnostic_array(self, f"{self.get_name()}: bridge", values, level, self.state))


def command_value(msg) -> float | None:
    """The command a ``COMMAND_TYPES`` message carries: ``data``, ``linear.x`` (of ``twist`` in a
    ``TwistStamped``) or the first element of a ``Float64MultiArray``; None for an empty array.
    """
    if hasattr(msg, "layout"):  # a multi-array: the robot has one actuated joint, data[0]
        return float(msg.data[0]) if len(msg.data) else None
    if hasattr(msg, "data"):
        return float(msg.data)
    return float(getattr(msg, "twist", msg).linear.x)  # TwistStamped holds a Twist


def task_rate_hz(env) -> float:
    """Ticks per second of real time for a task: 1 / its time step (CartPole 50 Hz, Acrobot 5 Hz),
    else its rendering rate (MountainCar has no time step: 30 Hz).
    """
    unwrapped = env.unwrapped
    step = getattr(unwrapped, "tau", None) or getattr(unwrapped, "dt", None)
    return 1.0 / float(step) if step else float(unwrapped.metadata.get("render_fps", 50))


def main(args: list[str] | None = None) -> int:
    """Console script ``gym_bridge_node``."""
    return run(GymBridgeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
