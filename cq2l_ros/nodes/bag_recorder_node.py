"""bag_recorder_node: records cq2l/transitions, or any typed topics, to a rosbag2 bag (MCAP or sqlite3).

Two modes, by the parameter ``topics``:

- empty (the default): ``cq2l/transitions``. Each message is validated against the transition
  contract first; an invalid one is counted and not recorded.
- a list of ``name`` or ``name:pkg/msg/Type`` (e.g. ``[joint_states, cmd, episode]``): those
  topics as they are, what ``ros2 bag record`` writes, so a robot's own log needs no
  ``ros2 bag``. A topic is subscribed once a publisher of it is in the graph (polled with
  ``get_topic_names_and_types``); its type comes from the graph when not given (a given type
  must match it). The subscription's QoS follows rosbag2's rule: reliable only if every
  publisher then present offers reliable, else best effort (robot drivers often publish
  ``joint_states`` best effort, which a reliable reader would not match); transient local if
  every one offers it (a latched topic's last message is recorded too), else volatile; keep
  last 1000. A publisher that comes later with a weaker QoS is not matched: start the robot first.

Messages are stored as received (CDR bytes, from ``raw=True`` subscriptions), stamped with the
middleware's reception time (``MessageInfo.received_timestamp``, taken when the message reached
the process, so a recorder whose callbacks run late on a loaded machine still logs when each
message came), or, with ``use_sim_time`` or a middleware that gives none, the node clock on
arrival (ROS time: sim time from ``/clock``; before the first ``/clock`` message that time is
zero). Callbacks may run out of reception order across topics, so messages wait
``REORDER_WINDOW`` seconds and are written in stamp order, made strictly increasing. The publishers' offered QoS
goes into the bag's metadata, and so does the task (``task_file``, or ``obs_dim`` and
``n_actions``) under "task", the key ``cq2l collect`` writes, so ``cq2l train`` needs no task
flags for the bag. The bag appears under its name only when
recording ends cleanly (Ctrl-C, SIGTERM, or ``max_messages`` reached), so a half-written bag
never looks complete.
"""

from __future__ import annotations

import heapq
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import Float32MultiArray

from cq2l_ros.data.bags import STORAGES, BagError, BagWriter, reliable_qos
from cq2l_ros.data.codec import CodecError, decode_message
from cq2l_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    TRANSITIONS_QOS,
    TRANSITIONS_TOPIC,
    WARN_THROTTLE,
    Param,
    ThrottledLog,
    declare_parameters,
    diagnostic_array,
    run,
)
from cq2l_ros.nodes.robot_io import message_type
from cq2l_ros.robot.bags import TypedBagWriter
from cq2l_ros.task import MAX_ACTIONS, MAX_OBS_DIM


def rosbags_qos(profile):
    """An rclpy ``QoSProfile`` as the ``rosbags`` Qos recorded in bag metadata."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(duration) -> QosTime:
        ns = duration.nanoseconds
        return QosTime(0x7FFFFFFF, 0xFFFFFFFF) if ns <= 0 or ns >= 2**63 - 1 else QosTime(ns // 10**9, ns % 10**9)

    history = {HistoryPolicy.KEEP_ALL: QosHistory.KEEP_ALL}.get(profile.history, QosHistory.KEEP_LAST)
    reliability = {ReliabilityPolicy.BEST_EFFORT: QosReliability.BEST_EFFORT}.get(profile.reliability, QosReliability.RELIABLE)
    durability = {DurabilityPolicy.TRANSIENT_LOCAL: QosDurability.TRANSIENT_LOCAL}.get(profile.durability, QosDurability.VOLATILE)
    return Qos(history, profile.depth, reliability, durability, t(profile.deadline), t(profile.lifespan),
               QosLiveliness.AUTOMATIC, t(profile.liveliness_lease_duration), False)


#: How often the graph is looked at for the topics still without a publisher (seconds).
GRAPH_POLL_PERIOD = 0.05
#: History of each typed subscription: slack for a burst while the writer is busy.
RECORD_DEPTH = 1000
#: Largest ``max_messages`` (a bag of about a day at 10 kHz).
MAX_MESSAGES = 10**9
#: Typed messages are held this long (seconds of stamps) and written in stamp order.
REORDER_WINDOW = 0.25


def recording_qos(offered: list[QoSProfile]) -> QoSProfile:
    """The QoS to record a topic with, from its publishers' offered QoS (rosbag2's rule, see the module docstring)."""
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=RECORD_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def parse_topic_entry(entry: str) -> tuple[str, str | None]:
    """``name`` or ``name:pkg/msg/Type`` -> (name, ``pkg/msg/Type`` or None); ``ValueError`` (one line)."""
    from cq2l_ros.robot.mapping import jazzy_typestore

    name, sep, type_name = entry.strip().partition(":")
    if not name:
        raise ValueError(f"entry {entry!r}: empty topic name")
    if not sep:
        return name, None
    if ":" in type_name:
        raise ValueError(f"entry {entry!r}: expected name or name:pkg/msg/Type")
    message_type(type_name)  # installed?
    parts = type_name.split("/")
    full = f"{parts[0]}/msg/{parts[-1]}"
    if full not in jazzy_typestore().fielddefs:
        raise ValueError(f"entry {entry!r}: {full} is not in the ROS 2 Jazzy message set the bag writer knows")
    return name, full


class BagRecorderNode(Node):
    """Writes every valid transitions message, or every message of the ``topics``, to one bag."""

    PARAMETERS = (
        Param("output", "", "bag folder to create (required; must not exist)", attribute="output"),
        Param("storage", "mcap", "storage plugin", choices=STORAGES, attribute="storage"),
        Param("topics", [], "topics to record as they are, each 'name' or 'name:pkg/msg/Type' (type from the graph "
              "when omitted), e.g. [joint_states, cmd, episode] (quote a typed entry: -p \"topics:=[joint_states, "
              "'cmd:std_msgs/msg/Float64']\"); empty: cq2l/transitions, validated",
              attribute="topic_entries"),
        Param("max_messages", 0, "stop after this many messages (0: until shut down); a value already "
              "reached stops at the next message", minimum=0, maximum=MAX_MESSAGES, live=True, attribute="max_messages"),
        Param("obs_dim", 0, "observation length: enforced on transitions (0: from the first message); with "
              "n_actions, the task written into the bag metadata", minimum=0, maximum=MAX_OBS_DIM, attribute="obs_dim"),
        Param("n_actions", 0, "number of actions of the task written into the bag metadata (with obs_dim; "
              "0: none)", minimum=0, maximum=MAX_ACTIONS, attribute="n_actions"),
        Param("task_file", "", "task YAML written into the bag metadata (instead of obs_dim and n_actions)",
              attribute="task_file"),
        WARN_THROTTLE,
    )

    def __init__(self, **kwargs) -> None:
        super().__init__("bag_recorder_node", **kwargs)
        #: Repeated warnings, at most one per kind per ``warn_throttle``.
        self.log = ThrottledLog(self.get_logger(), lambda: self.warn_period)
        declare_parameters(self, self.PARAMETERS)
        if not self.output:
            raise ValueError("parameter output: a bag folder is required")
        self.task = self._task()
        if self.task is not None and self.obs_dim and self.task.obs_dim != self.obs_dim:
            raise ValueError(f"parameter obs_dim: {self.obs_dim}, the task file's task has {self.task.obs_dim}")
        if self.task is not None and not self.topic_entries:
            self.obs_dim = self.task.obs_dim
        self.writer: BagWriter | TypedBagWriter | None = None
        self.closed: BagWriter | TypedBagWriter | None = None
        self.rejected = 0
        self.done = Future()
        self.exit_code = 0
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.create_timer(1.0, self.publish_diagnostics)
        if self.topic_entries:
            self._start_typed()
            return
        self.create_subscription(Float32MultiArray, TRANSITIONS_TOPIC, self.on_message, TRANSITIONS_QOS, raw=True)
        self.get_logger().info(f"recording {TRANSITIONS_TOPIC} to {self.output} ({self.storage})")

    def _task(self) -> Any:
        """The task of ``task_file`` or of ``obs_dim`` and ``n_actions``; None when neither is given."""
        from cq2l_ros.task import TaskError, TaskSpec, task_for

        try:
            if self.task_file:
                if self.n_actions:
                    raise ValueError("parameter n_actions: give task_file or obs_dim and n_actions, not both")
                return TaskSpec.from_yaml(self.task_file)
            if self.n_actions:
                if not self.obs_dim:
                    raise ValueError("parameter n_actions: needs obs_dim too (or a task_file)")
                return task_for(self.obs_dim, self.n_actions)
        except TaskError as err:
            raise ValueError(f"parameter {'task_file' if self.task_file else 'n_actions'}: {err}") from None
        return None

    def _metadata(self) -> dict[str, Any]:
        meta: dict[str, Any] = {"recorded_by": self.get_name()}
        if self.obs_dim:
            meta["obs_dim"] = self.obs_dim
        if self.task is not None:
            meta.update(obs_dim=self.task.obs_dim, n_actions=self.task.n_actions, task=self.task.to_dict())
        return meta

    def _fail(self, reason: str) -> None:
        """A fatal input error found while running: one line, exit code 2, stop."""
        self.get_logger().error(reason)
        self.exit_code = 2
        if not self.done.done():
            self.done.set_result(None)

    # ---- cq2l/transitions ------------------------------------------------------------------

    def _open(self) -> BagWriter:
        infos = self.get_publishers_info_by_topic(self.resolve_topic_name(TRANSITIONS_TOPIC))
        qos = rosbags_qos(infos[0].qos_profile) if infos else reliable_qos()
        try:
            return BagWriter(self.output, self.storage, self._metadata(), qos)
        except BagError as err:
            raise ValueError(str(err)) from None

    def on_message(self, raw: bytes) -> None:
        """Validate and append one message."""
        try:
            rows = decode_message(raw, self.obs_dim or None)
            self.obs_dim = self.obs_dim or (rows.shape[1] - 4) // 2
        except CodecError as err:
            self.rejected += 1
            self.log.warning("not recorded", f"message not recorded: {err}")
            return
        if self.writer is None:
            try:
                self.writer = self._open()
            except ValueError as err:
                self._fail(str(err))
                return
        # The node clock: ROS time, so sim time (use_sim_time and /clock) is honoured.
        self.writer.write_raw(bytes(raw), rows.shape[0], self.get_clock().now().nanoseconds)
        self._check_limit()

    def _check_limit(self) -> None:
        taken = sum(self.counts.values()) if self.topic_entries else self.writer.messages if self.writer else 0
        if self.max_messages and self.writer is not None and taken >= self.max_messages \
                and not self.done.done():
            self.done.set_result(None)

    # ---- typed topics ----------------------------------------------------------------------

    def _start_typed(self) -> None:
        """Check the ``topics`` entries, then subscribe each as its publishers appear."""
        self.wanted: dict[str, str | None] = {}  # resolved name -> type given (None: from the graph)
        for entry in self.topic_entries:
            try:
                name, type_name = parse_topic_entry(entry)
                try:
                    resolved = self.resolve_topic_name(name)
                except Exception as err:  # noqa: BLE001 - rcl's RCLError for an invalid name
                    raise ValueError(f"entry {entry!r}: not a valid topic name "
                                     f"({str(err).split(', at /')[0].removeprefix('failed to resolve name: ')})") from None
                if resolved in self.wanted:
                    raise ValueError(f"entry {entry!r}: {resolved} is listed twice")
            except ValueError as err:
                raise ValueError(f"parameter topics: {err}") from None
            self.wanted[resolved] = type_name
        #: Topic -> the QoS it is recorded with (subscribed topics only).
        self.subscribed: dict[str, QoSProfile] = {}
        self.types: dict[str, str] = {}
        self.offered: dict[str, Any] = {}  # topic -> the rosbags QoS of its first publisher (bag metadata)
        self.counts: dict[str, int] = {}
        self._pending: list[tuple[int, int, str, bytes]] = []  # (stamp, arrival, topic, CDR) not yet written
        self._sequence = 0
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self._discover()
        self.create_timer(GRAPH_POLL_PERIOD, self._discover)
        self.get_logger().info(f"recording {', '.join(self.wanted)} to {self.output} ({self.storage})")

    def _discover(self) -> None:
        """Subscribe the wanted topics that now have a publisher; fail on a type mismatch."""
        pending = [t for t in self.wanted if t not in self.subscribed]
        if not pending or self.done.done():
            return
        graph = dict(self.get_topic_names_and_types())
        for topic in pending:
            infos = self.get_publishers_info_by_topic(topic)
            if not infos or topic not in graph:
                continue
            types = sorted(set(graph[topic]))
            given = self.wanted[topic]
            if given is not None and given not in types:
                self._fail(f"parameter topics: {topic} has type {', '.join(types)} in the graph, not {given}")
                return
            if given is None and len(types) > 1:
                self._fail(f"parameter topics: {topic} has several types in the graph ({', '.join(types)}); "
                           f"give one as {topic}:pkg/msg/Type")
                return
            type_name = given or types[0]
            try:
                parse_topic_entry(f"{topic}:{type_name}")
            except ValueError as err:
                self._fail(f"parameter topics: {err}")
                return
            qos = recording_qos([i.qos_profile for i in infos])
            self.offered[topic] = rosbags_qos(infos[0].qos_profile)
            self.types[topic] = type_name
            self.counts[topic] = 0
            self.create_subscription(message_type(type_name), topic, self._recorder(topic), qos, raw=True)
            self.subscribed[topic] = qos
            if self.writer is not None:
                self.writer.add_topic(topic, type_name, self.offered[topic])
            self.get_logger().info(f"recording {topic} ({type_name}, {qos.reliability.name.lower()}, "
                                   f"{qos.durability.name.lower()})")
        waiting = [t for t in self.wanted if t not in self.subscribed]
        if waiting:
            self.log.info("waiting", f"waiting for a publisher of {', '.join(waiting)}")

    def _recorder(self, topic: str):
        def record(raw: bytes, info: Any) -> None:
            if self.done.done() or self.closed is not None:  # finished: a new bag would be refused
                return
            if self.writer is None:
                try:
                    self.writer = self._open_typed()
                except BagError as err:
                    self._fail(str(err))
                    return
            stamp = 0 if self.sim_time else int(info.get("received_timestamp", 0) or 0)
            # Else the node clock: ROS time, so sim time (use_sim_time and /clock) is honoured.
            stamp = stamp or self.get_clock().now().nanoseconds
            self._sequence += 1
            heapq.heappush(self._pending, (stamp, self._sequence, topic, bytes(raw)))
            self._flush(stamp - int(REORDER_WINDOW * 1e9))
            self.counts[topic] += 1
            self._check_limit()

        return record

    def _flush(self, before_ns: int | None = None) -> None:
        """Write the held typed messages stamped before ``before_ns`` (None: all), in stamp order."""
        while self._pending and (before_ns is None or self._pending[0][0] < before_ns):
            stamp, _, topic, raw = heapq.heappop(self._pending)
            self.writer.write_raw(topic, stamp, raw)

    def _open_typed(self) -> TypedBagWriter:
        writer = TypedBagWriter(self.output, self.storage, {**self._metadata(), "topics": dict(self.types)})
        for topic, type_name in self.types.items():
            writer.add_topic(topic, type_name, self.offered[topic])
        return writer

    # ---- both ------------------------------------------------------------------------------

    def publish_diagnostics(self) -> None:
        """Messages and rows written, messages rejected (typed: messages per topic, topics waiting)."""
        w = self.writer
        values: dict[str, Any] = {"messages": w.messages if w else 0}
        if self.topic_entries:
            values.update({f"messages {t}": n for t, n in self.counts.items()})
            values["topics_waiting"] = len(self.wanted) - len(self.subscribed)
        else:
            values.update(rows=w.rows if w else 0, rejected=self.rejected)
        self.diag_pub.publish(diagnostic_array(self, f"{self.get_name()}: recorder", values))

    def on_shutdown(self) -> None:
        """Close the bag (moves it into place)."""
        if self.writer is not None:
            if isinstance(self.writer, TypedBagWriter):
                self._flush()
            writer, self.writer = self.writer, None
            path = writer.close()
            self.closed = writer
            if isinstance(writer, TypedBagWriter):
                counts = ", ".join(f"{t} {n}" for t, n in self.counts.items())
                self.get_logger().info(f"wrote {path}: {writer.messages} messages ({counts})")
            else:
                self.get_logger().info(f"wrote {path}: {writer.messages} messages, {writer.rows} transitions")
        elif not self.exit_code and self.closed is None:
            self.get_logger().warning("no message recorded; no bag written")


def main(args: list[str] | None = None) -> int:
    """Console script ``bag_recorder_node``."""
    return run(BagRecorderNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
