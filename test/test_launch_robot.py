"""launch/robot_policy.launch.py: its arguments as launch_ros would hand them to policy_node (launch
is not installable here: the stand-ins of test_launch_params), and the node started with them,
serving a robot in its namespace over real DDS.
"""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from rosutil import Graph
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from test_launch_params import ROOT, is_plain, launch_nodes, launch_ros_params_file
from test_robot_mode import joint_state

from cq2l_ros.nodes.robot_io import COMMAND_QOS

ROBOT_LAUNCH = ROOT / "launch" / "robot_policy.launch.py"


@pytest.fixture
def checkpoint(tmp_path):
    from cq2l_ros.learners import Learner, make_config

    return str(Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json"))


def node_values(monkeypatch, **arguments) -> tuple[dict, dict]:
    (node,) = launch_nodes(monkeypatch, arguments, ROBOT_LAUNCH)
    values = {k: v for d in node["parameters"] for k, v in d.items()}
    return node, values


def test_the_robot_launch_file_gives_policy_node_plain_values(monkeypatch, checkpoint):
    node, values = node_values(monkeypatch)
    assert node["executable"] == "policy_node" and node["namespace"] == ""
    assert values == {"mapping_file": "robot_cartpole.yaml", "checkpoint": "", "use_sim_time": False}
    node, values = node_values(monkeypatch, mapping_file="/x/arm.yaml", checkpoint=checkpoint, namespace="robot1",
                               use_sim_time="True")
    assert node["namespace"] == "robot1"
    assert values == {"mapping_file": "/x/arm.yaml", "checkpoint": checkpoint, "use_sim_time": True}
    assert all(is_plain(v) for v in values.values())
    with pytest.raises(ValueError, match="launch argument use_sim_time: must be true or false"):
        node_values(monkeypatch, use_sim_time="sometimes")


def test_the_launched_policy_serves_a_robot_in_its_namespace(monkeypatch, tmp_path, checkpoint):
    node, values = node_values(monkeypatch, checkpoint=checkpoint, namespace="robot1")
    params_file = launch_ros_params_file(values, tmp_path / "launch_params_policy_node")
    cmd = [sys.executable, "-m", f"cq2l_ros.nodes.{node['executable']}", "--ros-args", "-r",
           f"__node:={node['name']}", "-r", f"__ns:=/{node['namespace']}", "--params-file", str(params_file)]
    graph = Graph()
    robot = graph.node("robot")
    states = robot.create_publisher(JointState, "/robot1/joint_states", COMMAND_QOS)
    commands, elsewhere = [], []
    robot.create_subscription(Float64, "/robot1/cmd", commands.append, COMMAND_QOS)
    robot.create_subscription(Float64, "/cmd", elsewhere.append, COMMAND_QOS)
    robot.create_timer(0.02, lambda: states.publish(joint_state(robot)))
    log = open(tmp_path / "policy_node.log", "w")  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        assert graph.spin_until(lambda: len(commands) >= 10, 90), (tmp_path / "policy_node.log").read_text()[-2000:]
        assert all(c.data in (-1.0, 1.0) for c in commands[:10]) and elsewhere == []
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(15)
        log.close()
        graph.close()
    assert proc.returncode == 0
