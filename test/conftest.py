"""Test isolation for DDS: a ROS domain of this test process's own, discovery on localhost only.

Set before rclpy is imported anywhere, so every node of every test in this process (and the
processes it starts) shares one domain that no other test process uses.
"""

from __future__ import annotations

import os

os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
