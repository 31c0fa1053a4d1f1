"""bag_recorder_node: records cq2l/transitions to a rosbag2 bag (MCAP or sqlite3).

Messages are stored as received (CDR bytes), stamped with the node clock (ROS time: sim time
from ``/clock`` with ``use_sim_time``); each is validated against the transition
contract first, and an invalid one is counted and not recorded. The publishers' offered QoS
goes into the bag's metadata. The bag appears under its name only when recording ends
cleanly (Ctrl-C, SIGTERM, or ``max_messages`` reached), so a half-written bag never looks
complete.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import Float32MultiArray

from cq2l_ros.data.bags import STORAGES, BagError, BagWriter, reliable_qos
from cq2l_ros.data.codec import CodecError, decode_message
from cq2l_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    TRANSITIONS_QOS,
    TRANSITIONS_TOPIC,
    Param,
    declare_parameters,
    diagnostic_array,
    run,
)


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


class BagRecorderNode(Node):
    """Writes every valid transitions message to one bag."""

    PARAMETERS = (
        Param("output", "", "bag folder to create (required; must not exist)", attribute="output"),
        Param("storage", "mcap", "storage plugin", choices=STORAGES, attribute="storage"),
        Param("max_messages", 0, "stop after this many messages (0: until shut down); a value already "
              "reached stops at the next message", minimum=0, live=True, attribute="max_messages"),
        Param("obs_dim", 0, "observation length to enforce (0: from the first message)", minimum=0,
              attribute="obs_dim"),
        Param("warn_throttle", 5.0, "seconds between repeated warnings", minimum=0.0, live=True,
              attribute="warn_period"),
    )

    def __init__(self, **kwargs) -> None:
        super().__init__("bag_recorder_node", **kwargs)
        declare_parameters(self, self.PARAMETERS)
        if not self.output:
            raise ValueError("parameter output: a bag folder is required")
        self.writer: BagWriter | None = None
        self.closed: BagWriter | None = None
        self.rejected = 0
        self.done = Future()
        self.exit_code = 0
        self.create_subscription(Float32MultiArray, TRANSITIONS_TOPIC, self.on_message, TRANSITIONS_QOS, raw=True)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self.create_timer(1.0, self.publish_diagnostics)
        self.get_logger().info(f"recording {TRANSITIONS_TOPIC} to {self.output} ({self.storage})")

    def _open(self) -> BagWriter:
        infos = self.get_publishers_info_by_topic(self.resolve_topic_name(TRANSITIONS_TOPIC))
        qos = rosbags_qos(infos[0].qos_profile) if infos else reliable_qos()
        try:
            return BagWriter(self.output, self.storage, {"obs_dim": self.obs_dim, "recorded_by": self.get_name()}, qos)
        except BagError as err:
            raise ValueError(str(err)) from None

    def on_message(self, raw: bytes) -> None:
        """Validate and append one message."""
        try:
            rows = decode_message(raw, self.obs_dim or None)
            self.obs_dim = self.obs_dim or (rows.shape[1] - 4) // 2
        except CodecError as err:
            self.rejected += 1
            self.get_logger().warning(f"message not recorded: {err}", throttle_duration_sec=self.warn_period)
            return
        if self.writer is None:
            try:
                self.writer = self._open()
            except ValueError as err:
                self.get_logger().error(str(err))
                self.exit_code = 2
                self.done.set_result(None)
                return
        # The node clock: ROS time, so sim time (use_sim_time and /clock) is honoured.
        self.writer.write_raw(bytes(raw), rows.shape[0], self.get_clock().now().nanoseconds)
        if self.max_messages and self.writer.messages >= self.max_messages and not self.done.done():
            self.done.set_result(None)

    def publish_diagnostics(self) -> None:
        """Messages and rows written, messages rejected."""
        w = self.writer
        values = {"messages": w.messages if w else 0, "rows": w.rows if w else 0, "rejected": self.rejected}
        self.diag_pub.publish(diagnostic_array(self, f"{self.get_name()}: recorder", values))

    def on_shutdown(self) -> None:
        """Close the bag (moves it into place)."""
        if self.writer is not None:
            writer, self.writer = self.writer, None
            path = writer.close()
            self.closed = writer
            self.get_logger().info(f"wrote {path}: {writer.messages} messages, {writer.rows} transitions")
        elif not self.exit_code and self.closed is None:
            self.get_logger().warning("no valid message received; no bag written")


def main(args: list[str] | None = None) -> int:
    """Console script ``bag_recorder_node``."""
    return run(BagRecorderNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
