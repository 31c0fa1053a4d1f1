"""cq2l_ros: offline CQ2L (conservative quantum Q-learning) for ROS 2.

The core (``quantum``, ``qfunctions``, ``learners``, ``data``, ...) is plain numpy and never
imports rclpy; only ``cq2l_ros.nodes`` does.
"""

__version__ = "0.1.0"
