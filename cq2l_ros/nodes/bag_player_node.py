"""bag_player_node: plays a transitions bag onto cq2l/transitions.

The whole bag is validated before the first message goes out, so a corrupt or truncated bag
is an error and a non-zero exit with nothing published: one streaming pass validates, a second
streams the messages out as they are published, and neither holds the bag in memory. ``rate`` > 0 paces messages at that
many per second; ``rate`` = 0 plays as fast as the subscribers take it without loss: reliable keep-all
QoS on both ends (samples wait in the reader's history, never overwritten), ``chunk``
messages per timer tick, and at the end the player waits until every subscriber has
acknowledged everything before it exits. ``rate``, ``chunk``, ``wait_for_subscribers`` and
``ack_timeout`` may change while it plays (``ros2 param set``).
"""

from __future__ import annotations

import time

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float32MultiArray

from cq2l_ros.data.bags import BagError, iter_bag_messages, scan_bag
from cq2l_ros.nodes.common import (
    TRANSITIONS_QOS,
    TRANSITIONS_TOPIC,
    Param,
    RCLError,
    ThrottledLog,
    declare_parameters,
    run,
)

#: Fastest paced rate (messages per second); faster than this, rate 0 (as fast as taken) is the mode.
MAX_RATE = 100_000.0
#: Most messages per tick at rate 0 (one tick publishes them without yielding to the executor).
MAX_CHUNK = 10_000


class BagPlayerNode(Node):
    """Publishes a bag's messages (CDR bytes as stored) and exits."""

    PARAMETERS = (
        Param("bag", "", "bag folder or .mcap/.db3 file to play (required)"),
        Param("rate", 0.0, "messages per second (0: as fast as subscribers take them)", minimum=0.0,
              maximum=MAX_RATE, live=True, attribute="rate", on_change=lambda node, _rate: node.start_timer()),
        Param("chunk", 50, "messages per timer tick when rate = 0", minimum=1, maximum=MAX_CHUNK, live=True,
              attribute="chunk"),
        Param("wait_for_subscribers", 1, "subscribers to wait for before playing", minimum=0, maximum=1000, live=True,
              attribute="wait_for"),
        Param("ack_timeout", 60.0, "seconds to wait for the final acknowledgements (the executor waits)", minimum=0.1,
              maximum=600.0, live=True, attribute="ack_timeout"),
    )

    def __init__(self, **kwargs) -> None:
        super().__init__("bag_player_node", **kwargs)
        self.log = ThrottledLog(self.get_logger())
        bag = declare_parameters(self, self.PARAMETERS)["bag"]
        if not bag:
            raise ValueError("parameter bag: a bag is required")
        try:
            summary = scan_bag(bag)  # validates every message first, keeping none
        except BagError as err:
            raise ValueError(str(err)) from None
        self.bag = bag
        self.total_rows = summary.rows
        self.total_messages = summary.messages
        self._messages = iter_bag_messages(bag)  # the second pass, read as it is published
        self._pending: bytes | None = None  # read but not yet taken by the writer
        self.pub = self.create_publisher(Float32MultiArray, TRANSITIONS_TOPIC, TRANSITIONS_QOS)
        self.done = Future()
        self.exit_code = 0
        self.sent = 0
        self.backoffs = 0
        self.started = 0.0
        self.get_logger().info(f"playing {bag}: {self.total_messages} messages, {self.total_rows} transitions")
        self.timer = None
        self.start_timer()

    def start_timer(self) -> None:
        """(Re)start the publishing timer at the period ``rate`` asks for (a live change of rate)."""
        if self.timer is not None:
            if self.timer.is_canceled():  # finished: a late change of rate starts nothing
                return
            self.timer.cancel()
            self.destroy_timer(self.timer)
        self.timer = self.create_timer(1.0 / self.rate if self.rate > 0 else 0.01, self.on_timer)

    def on_timer(self) -> None:
        """Wait for subscribers, then publish (paced or in acknowledged chunks)."""
        if self.sent == 0 and self.started == 0.0:
            if self.pub.get_subscription_count() < self.wait_for:
                self.log.info("waiting", "waiting for subscribers")
                return
            self.started = time.perf_counter()
        end = self.sent + 1 if self.rate > 0 else min(self.total_messages, self.sent + self.chunk)
        while self.sent < end:
            if self._pending is None:
                try:
                    self._pending = next(self._messages)[1]
                except (StopIteration, BagError) as err:
                    # The bag changed on disk between the two passes.
                    reason = err if isinstance(err, BagError) else f"{self.bag}: ended after {self.sent} messages"
                    self.get_logger().error(f"{reason} (validated {self.total_messages})")
                    self.exit_code = 1
                    self._finish()
                    return
            try:
                self.pub.publish(self._pending)
            except RCLError:
                # The keep-all writer history is full (subscribers are behind): this is the
                # back-pressure; try again on the next tick.
                self.backoffs += 1
                return
            self._pending = None
            self.sent += 1
        if self.sent >= self.total_messages:
            # Keep-all reliable on both ends: nothing is overwritten, so waiting once for the
            # subscribers' acknowledgements at the end is enough to know all was delivered.
            if not self.pub.wait_for_all_acked(Duration(seconds=self.ack_timeout)):
                self.get_logger().error("subscribers did not acknowledge everything in time")
                self.exit_code = 1
            self._finish()

    def _finish(self) -> None:
        seconds = time.perf_counter() - self.started
        self.timer.cancel()
        self._messages.close()
        self.get_logger().info(
            f"played {self.sent} messages ({self.total_rows if self.sent == self.total_messages else '?'} "
            f"transitions) in {seconds:.2f}s ({self.backoffs} back-offs to a full writer queue)"
        )
        self.done.set_result(self.sent)

    def on_shutdown(self) -> None:
        """Close the bag if playing stopped early."""
        self._messages.close()


def main(args: list[str] | None = None) -> int:
    """Console script ``bag_player_node``."""
    return run(BagPlayerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
