"""The suite's DDS shares no memory between processes (see conftest.py): nodes of this process
and of the processes it starts use UDP on the loopback interface, not Fast DDS's shared-memory
transport, whose segments a killed node leaves behind for the next one to reopen."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from std_msgs.msg import Int32

from cq2l_ros.nodes.common import IO_QOS

CHILD = r"""
import time
import rclpy
from std_msgs.msg import Int32
rclpy.init()
node = rclpy.create_node("isolation_child")
node.create_publisher(Int32, "isolation", 10)
received = []
node.create_subscription(Int32, "isolation_ping", lambda m: received.append(m.data), 10)
deadline = time.monotonic() + 30
while not received and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(received), sum("/dev/shm/fastrtps" in line for line in open("/proc/self/maps")))
"""


def shared_memory_mappings(pid: int | str = "self") -> int:
    return sum("/dev/shm/fastrtps" in line for line in Path(f"/proc/{pid}/maps").read_text().splitlines())


def test_nodes_here_and_in_started_processes_talk_over_udp_only(graph):
    node = graph.node("isolation_parent")
    ping = node.create_publisher(Int32, "isolation_ping", IO_QOS)
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             stdin=subprocess.DEVNULL)
    try:
        assert graph.spin_until(lambda: node.count_publishers("isolation") == 1, 30)  # discovery works
        assert graph.spin_until(lambda: ping.get_subscription_count() == 1, 30)
        ping.publish(Int32(data=1))
        out, err = child.communicate(timeout=60)
    finally:
        child.kill()
    assert child.returncode == 0, err
    assert out.split() == ["1", "0"]  # the child got the message and maps no shared memory
    assert shared_memory_mappings() == 0
