"""A bare rclpy echo node: the baseline the policy's round trip is compared with.

It answers every ``observation`` with an ``action`` (Int32 0), nothing else: what any rclpy
node costs for one request/answer on this machine.
"""

from __future__ import annotations

import rclpy
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import Float32MultiArray, Int32

from cq2l_ros.nodes.common import IO_QOS


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("echo_node")
    pub = node.create_publisher(Int32, "action", IO_QOS)
    answer = Int32(data=0)
    node.create_subscription(Float32MultiArray, "observation", lambda _msg: pub.publish(answer), IO_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
