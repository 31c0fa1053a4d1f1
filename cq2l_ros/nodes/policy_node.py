"""policy_node: answers each valid observation with the greedy action and its Q-values.

Subscribes ``observation`` (Float32MultiArray, 1-D) and ``cq2l/policy_model`` (String with
checkpoint JSON, transient_local); publishes ``action`` (Int32) and ``q_values``
(Float32MultiArray). Invalid observations get no answer, a throttled warning and a counter in
``/diagnostics``; a model that does not validate is rejected and the old one kept. An
observation whose Q-values are not finite (a model that overflows) gets no answer either,
counted as ``nonfinite_q``; an unexpected exception in a callback is counted and logged,
never the end of the node.

With a robot mapping (``mapping_file``, see ``cq2l_ros.robot.mapping``) the node talks the
robot's own messages instead: it subscribes the mapping's observation topics (typed, best
effort, synchronised by approximate time when there are several), builds the observation with
the mapping and publishes the greedy action's command on the mapping's command topic, stamped
with the observation's stamp when the command type has a header (``q_values`` as before; no
``observation`` / ``action``). A message lacking a mapped joint or field is counted
(``skipped``) and gets no answer. Every other observation gets a command: the mapping's safe
command, counted per reason in ``/diagnostics`` (``safe_<reason>``), when

- ``stale``: it is older than the mapping's ``max_age`` by the node clock;
- ``no_model``: no model has come yet;
- ``disagreement``: the networks of the model (A and B) disagree on the greedy action's value
  by more than ``disagreement_threshold`` (an out-of-distribution sign; the spread is
  published as ``disagreement_last`` / ``disagreement_max``);
- ``non_finite``: a value is NaN or infinite, or the Q-values overflow.

``mapping_file`` is live: a set loads and validates the new mapping (a file that does not
load is refused with the mapping's one-line reason; the same path again reloads an edited file),
refuses one whose observation size and action count do not fit the served model (with no model
yet any is taken, and a model must then fit it), and otherwise swaps the command side (action table,
safe command, topic and type) between two observations in one reference assignment, with a new
publisher only if the topic or type changed; new observation topics, types or synchronisation
rebuild the subscriptions (the old ones are destroyed; the counters carry on). Switching
between the ``observation`` / ``action`` interface and a mapping ('' to a file or back) is
refused: it changes what the node subscribes and publishes under its clients, so it takes a
restart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float32MultiArray, Int32, String

from cq2l_ros.checkpoint import Checkpoint, CheckpointError, GreedyPolicy
from cq2l_ros.data.codec import CodecError, VectorParser, serialize_int32_cdr, serialize_vector_cdr
from cq2l_ros.export.primitives import PrimitiveQValues, parse_backend
from cq2l_ros.nodes.common import (
    ACTION_TOPIC,
    ANSWER_QOS,
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    MODEL_QOS,
    MODEL_TOPIC,
    OBSERVATION_QOS,
    OBSERVATION_TOPIC,
    Q_VALUES_TOPIC,
    Param,
    RCLError,
    declare_parameters,
    diagnostic_array,
    run,
)
from cq2l_ros.nodes.robot_io import (
    MappedCommand,
    MappedInputs,
    MemberValues,
    command_messages,
    disagreement,
    mapping_path,
    message_type,
    now_ns,
    same_inputs,
)
from cq2l_ros.quantum.density import parse_noise

REJECT_REASONS = ("no_model", "empty", "wrong_length", "non_finite", "malformed")
#: Why a mapped observation got the safe command (see the module docstring).
SAFE_REASONS = ("stale", "no_model", "disagreement", "non_finite")
#: Q-values beyond this are infinite on the wire (Float32MultiArray).
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _noise_model(text: str):
    """The noise model a ``noise`` parameter names (None for '')."""
    return parse_noise(text) if text else None


def _warn_period_changed(node: PolicyNode, period: float) -> None:
    if node.mapping is not None:
        node.inputs.warn_period = period


def _load_mapping(name: str):
    """The validated ``RobotMapping`` a ``mapping_file`` parameter names (None for ''); ``MappingError`` if not."""
    if not name:
        return None
    from cq2l_ros.robot.mapping import RobotMapping

    return RobotMapping.from_yaml(mapping_path(name))


def _check_mapping(node: PolicyNode, mapping) -> None:
    """Refuse (``ValueError``) a new mapping that switches the interface or does not fit the served model."""
    if (mapping is None) != (node.mapping is None):
        now, asked = ("a robot mapping", "the observation/action interface") if mapping is None else (
            "the observation/action interface", "a robot mapping")
        raise ValueError(f"the node serves {now}; switching the interface to {asked} at run time is refused "
                         "(restart the node with the mapping_file wanted)")
    if mapping is None:
        return
    policy = node.policy
    if policy is not None and (policy.obs_dim, policy.n_actions) != (mapping.obs_dim, mapping.n_actions):
        raise ValueError(f"{mapping.path} gives {mapping.obs_dim} inputs and {mapping.n_actions} actions, the model "
                         f"served takes {policy.obs_dim} and {policy.n_actions}")
    command_messages(mapping)  # types rclpy has, values its messages take: nothing may fail in the swap
    for spec in mapping.inputs:
        message_type(spec.type_name)


def _mapping_changed(node: PolicyNode, mapping) -> None:
    if mapping is not None:
        node.use_mapping(mapping)


class PolicyNode(Node):
    """Serves a ``GreedyPolicy`` over DDS; models swap atomically between two observations."""

    #: Live: the readout (shots, noise), q_values on or off, the mapping, the safety threshold, warnings.
    PARAMETERS = (
        Param("checkpoint", "", "checkpoint JSON to load at start ('' = none)", attribute="checkpoint_path"),
        Param("subscribe_model", True, "take new models from cq2l/policy_model", attribute="subscribe_model"),
        Param("shots", 0, "measurements per observable for the readout (0 = exact)", minimum=0, live=True,
              attribute="shots"),
        Param("noise", "", "noise model of the circuits, as `cq2l evaluate --noise` (e.g. depol1=0.001,"
              "depol2=0.01,damping=0.001,readout=0.02, or a JSON/YAML file; '' = none)", live=True,
              attribute="noise", convert=_noise_model),
        Param("backend", "statevector", "what runs the circuits, as `cq2l evaluate --backend`: statevector (the "
              "package's own simulation), qiskit:NAME (Aer's EstimatorV2) or qiskit-sampler:NAME (SamplerV2), NAME aer "
              "or a device such as fake_sherbrooke (its noise, routed circuits); a Qiskit backend reads the shots at "
              "each model's install and brings its own noise (the noise parameter is not used)",
              attribute="backend", convert=parse_backend),
        Param("publish_q_values", True, "also publish q_values for each answer", live=True,
              attribute="publish_q_values"),
        Param("seed", 0, "seed of the finite-shot sampler"),
        Param("diagnostics_period", 1.0, "seconds between /diagnostics messages", minimum=0.05),
        Param("warn_throttle", 5.0, "seconds between repeated warnings", minimum=0.0, live=True,
              attribute="warn_period", on_change=_warn_period_changed),
        Param("queue_depth", 0, "observation history: 0 keeps all (every observation answered, in order), "
              "N > 0 keeps the newest N", minimum=0),
        Param("mapping_file", "", "robot mapping YAML (a bare name is also looked up in the package's config "
              "folder): typed observation topics in, the action's command out, safe command ('' = observation / "
              "action). Live: a new file's action table, safe command and topics take over from the next "
              "observation; a file that does not load or does not fit the model is refused, and so is a switch "
              "between '' and a file (restart for that)", live=True, convert=_load_mapping, on_change=_mapping_changed,
              validate=_check_mapping),
        Param("disagreement_threshold", math.inf, "with a mapping: the safe command when the networks' values of "
              "the greedy action differ by more than this (inf = never)", minimum=0.0, maximum=math.inf, live=True,
              attribute="disagreement_threshold"),
    )

    def __init__(self, **kwargs) -> None:
        super().__init__("policy_node", **kwargs)
        values = declare_parameters(self, self.PARAMETERS)
        seed, period, depth = values["seed"], values["diagnostics_period"], values["queue_depth"]
        io_qos = OBSERVATION_QOS if depth == 0 else QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        mapping = values["mapping_file"]
        #: With a mapping: its command side (``.mapping``, the table, the publisher), swapped whole.
        self.command: MappedCommand | None = None
        self.rng = np.random.default_rng(seed)
        self.parser = VectorParser()
        self.policy: GreedyPolicy | None = None
        self.model_info: dict = {}
        self.answered = 0
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.models_loaded = 0
        self.models_rejected = 0
        self.busy_seconds = 0.0
        self.nonfinite_q = 0  # observations left unanswered: the model's Q-values overflow
        self.callback_errors = 0
        self.member_values: MemberValues | None = None
        self.safe = dict.fromkeys(SAFE_REASONS, 0)
        self.commands = 0  # mapped observations answered with the greedy action's command
        self.disagreement_last = self.disagreement_max = 0.0

        self.action_pub = self.create_publisher(Int32, ACTION_TOPIC, ANSWER_QOS)
        self.q_pub = self.create_publisher(Float32MultiArray, Q_VALUES_TOPIC, ANSWER_QOS)
        self.publish_failures = 0
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        # Raw subscription: the CDR bytes go through the package's strict parser, so any
        # malformed message is one counted rejection, never an exception in the executor.
        if mapping is None:
            self.create_subscription(Float32MultiArray, OBSERVATION_TOPIC, self._guarded(self.on_observation), io_qos,
                                     raw=True)
        else:
            self.command = MappedCommand(self, mapping)
            self.inputs = MappedInputs(self, mapping, self.on_mapped_observation,
                                       warn_period=self.warn_period, guard=self._guarded)
        if self.subscribe_model:
            self.create_subscription(String, MODEL_TOPIC, self._guarded(self.on_model), MODEL_QOS)
        if self.checkpoint_path:
            try:
                self._install(Checkpoint.load(self.checkpoint_path), f"file {self.checkpoint_path}")
            except CheckpointError as err:
                raise ValueError(f"parameter checkpoint: {err}") from None
        self.create_timer(period, self._guarded(self.publish_diagnostics))
        self.get_logger().info(
            f"policy ready: model {'loaded' if self.policy else 'awaited on ' + MODEL_TOPIC}, shots={self.shots}"
        )

    @property
    def mapping(self):
        """The robot mapping in use (None: the observation/action interface)."""
        command = self.command
        return command.mapping if command is not None else None

    def use_mapping(self, mapping) -> None:
        """Serve through ``mapping`` from the next observation on (checked by ``_check_mapping``):
        the command side in one assignment, the inputs rebuilt only if their topics changed.
        """
        old = self.command
        publisher = old.publisher if old.same_topic(mapping) else None
        self.command = MappedCommand(self, mapping, publisher=publisher)  # one assignment: the whole table
        if publisher is None:
            self.destroy_publisher(old.publisher)
        if same_inputs(self.inputs.mapping, mapping):
            self.inputs.mapping = mapping
        else:
            previous = self.inputs
            previous.destroy()
            self.inputs = MappedInputs(self, mapping, self.on_mapped_observation, warn_period=self.warn_period,
                                       guard=self._guarded)
            self.inputs.skipped, self.inputs.received = previous.skipped, previous.received
        self.get_logger().info(f"mapping {mapping.path}: {mapping.obs_dim} inputs from "
                               f"{', '.join(x.topic for x in mapping.inputs)}, {mapping.n_actions} commands on "
                               f"{mapping.command.topic} ({mapping.command.type_name})")

    def _guarded(self, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback`` with any exception counted and logged (throttled) instead of ending the
        node: an executor re-raises what a callback raises, and spin would stop.
        """

        def guarded(*args: Any) -> None:
            try:
                callback(*args)
            except Exception as err:  # noqa: BLE001 - no message or model may end the node
                self.callback_errors += 1
                self.get_logger().error(f"{callback.__name__} failed ({type(err).__name__}): {err}",
                                        throttle_duration_sec=self.warn_period)

        return guarded

    # ---- models ------------------------------------------------------------------------

    def _install(self, checkpoint: Checkpoint, source: str) -> None:
        policy = GreedyPolicy(checkpoint)
        mapping = self.mapping
        if mapping is not None and (policy.obs_dim, policy.n_actions) != (mapping.obs_dim, mapping.n_actions):
            raise CheckpointError(f"{source}: the model takes {policy.obs_dim} inputs and {policy.n_actions} actions, "
                                  f"the mapping {mapping.path} gives {mapping.obs_dim} and {mapping.n_actions}")
        if self.backend is not None and mapping is not None:
            raise CheckpointError(f"{source}: a Qiskit backend serves the observation/action interface only, "
                                  "not a mapping")
        #: Q-values through a Qiskit primitive (None: the policy's own statevector path).
        self.circuits = None if self.backend is None else PrimitiveQValues(checkpoint, self.backend, self.shots)
        self.member_values = MemberValues(policy)  # cheap; a mapped answer reads each network
        self.policy = policy  # one assignment: the next observation sees the whole new model
        self.models_loaded += 1
        self.model_info = {
            "env_id": checkpoint.metadata.get("env_id", "?"),
            "updates": checkpoint.metadata.get("updates", "?"),
            "kind": checkpoint.architecture.get("kind"),
        }
        self.get_logger().info(
            f"model from {source}: {self.model_info['kind']} for {self.model_info['env_id']}, "
            f"{self.model_info['updates']} updates"
        )

    def on_model(self, msg: String) -> None:
        """Validate and swap in a model; an invalid one is rejected and the old one kept."""
        try:
            checkpoint = Checkpoint.from_json(msg.data, MODEL_TOPIC)
            self._install(checkpoint, MODEL_TOPIC)
        except (CheckpointError, ValueError) as err:
            self.models_rejected += 1
            self.get_logger().error(f"rejected model: {err}", throttle_duration_sec=self.warn_period)
        except Exception as err:  # noqa: BLE001 - whatever a message does, the node must not die
            self.models_rejected += 1
            self.get_logger().error(f"rejected model ({type(err).__name__}): {err}",
                                    throttle_duration_sec=self.warn_period)

    # ---- observations ------------------------------------------------------------------

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self.get_logger().warning(
            f"observation ignored ({reason}): {detail}", throttle_duration_sec=self.warn_period
        )

    def parse_observation(self, raw: bytes) -> np.ndarray | None:
        """The observation vector, or None after counting why it cannot be used."""
        try:
            dims, offset, data = self.parser.parse(raw)
        except CodecError as err:
            self._reject("malformed", str(err))
            return None
        n_values = len(data)
        if n_values == 0:
            self._reject("empty", "no values")
            return None
        if dims and (offset != 0 or math.prod(d[1] for d in dims) != n_values):
            self._reject("malformed", f"layout {dims} (offset {offset}) does not describe {n_values} values")
            return None
        if self.policy is None:
            self._reject("no_model", "no model yet")
            return None
        if n_values != self.policy.obs_dim:
            self._reject("wrong_length", f"{n_values} values, the model takes {self.policy.obs_dim}")
            return None
        values = data.tolist()  # a handful of floats: plain Python is cheaper than numpy here
        if not all(map(math.isfinite, values)):
            self._reject("non_finite", "NaN or Inf")
            return None
        return np.array(values)

    def on_observation(self, raw: bytes) -> None:
        """Answer with the greedy action (and the Q-values)."""
        start = time.perf_counter()
        obs = self.parse_observation(raw)
        if obs is None:
            return
        policy, circuits = self.policy, self.circuits
        q = policy.q_values(obs, self.shots, self.rng, self.noise) if circuits is None else circuits.q_values(obs)
        if not all(-FLOAT32_MAX <= v <= FLOAT32_MAX for v in q.tolist()):  # NaN fails both
            self.nonfinite_q += 1
            self.get_logger().warning(f"observation not answered: Q-values {q.tolist()} are not finite in float32 "
                                      "(the model overflows, e.g. a huge lambda or nu)",
                                      throttle_duration_sec=self.warn_period)
            return
        # Pre-serialised answers: the same CDR bytes as Int32 / Float32MultiArray messages,
        # without building Python message objects on the hot path.
        try:
            self.action_pub.publish(serialize_int32_cdr(int(np.argmax(q))))
            if self.publish_q_values:
                self.q_pub.publish(serialize_vector_cdr(q, "action"))
        except RCLError as err:  # keep-all history full: a matched reader stopped acknowledging
            self.publish_failures += 1
            self.get_logger().warning(f"answer not published: {err}", throttle_duration_sec=self.warn_period)
            return
        self.answered += 1
        self.busy_seconds += time.perf_counter() - start

    def on_mapped_observation(self, obs: np.ndarray, stamp_ns: int) -> None:
        """Answer a robot observation with the greedy action's command, or the safe command."""
        start = time.perf_counter()
        command, values_of = self.command, self.member_values  # one table for the whole answer
        mapping = command.mapping
        age = (now_ns(self) - stamp_ns) * 1e-9
        if mapping.max_age is not None and age > mapping.max_age:
            self._answer_safe(command, "stale", stamp_ns, f"observation {age:.3f}s old, max_age {mapping.max_age:g}s")
            return
        if values_of is None:
            self._answer_safe(command, "no_model", stamp_ns, "no model yet")
            return
        if not np.all(np.isfinite(obs)):
            self._answer_safe(command, "non_finite", stamp_ns, f"observation {obs.tolist()} is not finite")
            return
        values = values_of(obs, self.shots, self.rng, self.noise)
        q = values.mean(axis=0)
        if not all(-FLOAT32_MAX <= v <= FLOAT32_MAX for v in q.tolist()):
            self.nonfinite_q += 1
            self._answer_safe(command, "non_finite", stamp_ns, f"Q-values {q.tolist()} are not finite in float32")
            return
        action, spread = disagreement(values)
        self.disagreement_last, self.disagreement_max = spread, max(self.disagreement_max, spread)
        try:
            if spread > self.disagreement_threshold:
                self._answer_safe(command, "disagreement", stamp_ns, f"the networks differ by {spread:.4g} on the greedy "
                                  f"action's value (threshold {self.disagreement_threshold:g})")
            else:
                command.publish(action, stamp_ns)
                self.commands += 1
            if self.publish_q_values:
                self.q_pub.publish(serialize_vector_cdr(q, "action"))
        except RCLError as err:
            self.publish_failures += 1
            self.get_logger().warning(f"answer not published: {err}", throttle_duration_sec=self.warn_period)
            return
        self.answered += 1
        self.busy_seconds += time.perf_counter() - start

    def _answer_safe(self, command: MappedCommand, reason: str, stamp_ns: int, detail: str) -> None:
        self.safe[reason] += 1
        self.get_logger().warning(f"safe command ({reason}): {detail}", throttle_duration_sec=self.warn_period)
        try:
            command.publish(None, stamp_ns)
        except RCLError as err:
            self.publish_failures += 1
            self.get_logger().warning(f"safe command not published: {err}", throttle_duration_sec=self.warn_period)

    def publish_diagnostics(self) -> None:
        """Counters and the model in use."""
        values = {"answered": self.answered, "publish_failures": self.publish_failures,
                  "models_loaded": self.models_loaded,
                  "models_rejected": self.models_rejected, "shots": self.shots,
                  "nonfinite_q": self.nonfinite_q, "callback_errors": self.callback_errors,
                  "mean_answer_us": 1e6 * self.busy_seconds / max(1, self.answered)}
        values.update({f"rejected_{k}": v for k, v in self.rejected.items()})
        values.update({f"model_{k}": v for k, v in self.model_info.items()})
        if self.mapping is not None:
            values.update({"commands": self.commands, "skipped": self.inputs.skipped_total,
                           "disagreement_last": self.disagreement_last, "disagreement_max": self.disagreement_max,
                           "disagreement_threshold": self.disagreement_threshold})
            values.update({f"safe_{k}": v for k, v in self.safe.items()})
            values.update({f"skipped {k}": v for k, v in self.inputs.skipped.items()})
        level = DiagnosticStatus.OK if self.policy is not None else DiagnosticStatus.WARN
        message = "serving" if self.policy is not None else "no model yet"
        self.diag_pub.publish(diagnostic_array(self, f"{self.get_name()}: policy", values, level, message))


def main(args: list[str] | None = None) -> int:
    """Console script ``policy_node``."""
    return run(PolicyNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
