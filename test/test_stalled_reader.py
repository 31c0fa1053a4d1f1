"""A reader of the policy's answers that stops acknowledging must not cost the other clients anything."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from rclpy.parameter import Parameter
from std_msgs.msg import Float32MultiArray, Int32

from cq2l_ros.learners import Learner, make_config
from cq2l_ros.nodes.common import IO_QOS, OBSERVATION_QOS, float_array_msg

# A normal reader of the answers in its own process (stopped with SIGSTOP by the test).
READER = r"""
import rclpy
from std_msgs.msg import Int32
from cq2l_ros.nodes.common import IO_QOS
rclpy.init()
node = rclpy.create_node("other_client")
node.create_subscription(Int32, "action", lambda _m: None, IO_QOS)
rclpy.spin(node)
"""



def test_a_stopped_reader_does_not_block_or_drop_another_clients_answers(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=3)).checkpoint().save(tmp_path / "m.json")
    policy = graph.add(PolicyNode(context=graph.context, parameter_overrides=[
        Parameter("checkpoint", value=str(ckpt)), Parameter("publish_q_values", value=False)]))
    client = graph.node("client")
    obs_pub = client.create_publisher(Float32MultiArray, "observation", OBSERVATION_QOS)
    answers = []
    client.create_subscription(Int32, "action", lambda m: answers.append(m.data), IO_QOS)
    other = subprocess.Popen([sys.executable, "-c", READER], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert graph.spin_until(lambda: policy.count_subscribers("action") == 2
                                and obs_pub.get_subscription_count() == 1, 20)
        msg = float_array_msg([0.01, 0.02, -0.01, 0.03], "observation")
        obs_pub.publish(msg)
        assert graph.spin_until(lambda: len(answers) == 1)
        other.send_signal(signal.SIGSTOP)  # from now on it acknowledges nothing
        # More answers than a keep-all writer holds for a reader that does not acknowledge (5,000
        # in Fast DDS): with keep-all answer writers the history fills, each publish then blocks
        # and fails.
        sent = 1
        start = time.monotonic()
        for _ in range(26):
            for _ in range(200):
                obs_pub.publish(msg)
                sent += 1
            assert graph.spin_until(lambda n=sent: len(answers) == n, 5.0), (len(answers), sent)
            assert policy.publish_failures == 0
        assert time.monotonic() - start < 30
        assert answers == [answers[0]] * sent
    finally:
        other.send_signal(signal.SIGCONT)
        other.kill()
        other.wait()
