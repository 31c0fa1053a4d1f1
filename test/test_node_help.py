"""Each node's console script: ``--help`` prints its parameters without starting the node; bad
arguments are one-line errors with exit code 2. Run as real processes, as a shell would.
"""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest
from rclpy.parameter import Parameter
from rosutil import Graph
from test_bags import make_transitions

from cq2l_ros.data.bags import write_bag
from cq2l_ros.nodes.common import RCLPY_PARAMETERS

#: module -> node class
NODES = {"bag_recorder_node": "BagRecorderNode", "bag_player_node": "BagPlayerNode", "trainer_node": "TrainerNode",
         "gym_bridge_node": "GymBridgeNode", "policy_node": "PolicyNode"}


def run_main(module: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """The console entry ``main()`` of ``module`` with ``args`` (sys.argv), in a new process."""
    code = f"import sys; from cq2l_ros.nodes.{module} import main; sys.exit(main())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=timeout)


def node_class(module: str):
    return getattr(importlib.import_module(f"cq2l_ros.nodes.{module}"), NODES[module])


@pytest.mark.parametrize("module", sorted(NODES))
@pytest.mark.parametrize("args", [["--help"], ["-h"], ["--ros-args", "-p", "seed:=3", "--help"]])
def test_help_lists_every_parameter_and_does_not_start_the_node(module, args):
    result = run_main(module, *args)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # no node: nothing logged
    assert result.stdout.startswith(f"usage: {module}")
    lines = result.stdout.splitlines()
    for spec in node_class(module).PARAMETERS:
        line = next(x for x in lines if x.startswith(f"  {spec.name} ("))
        assert spec.type.name.lower().replace("_array", " array") in line
        assert ("live" if spec.live else "read-only") in line and "default" in line
        if spec.minimum is not None:
            assert f">= {spec.minimum}" in line
        assert spec.description.split()[0] in result.stdout


@pytest.mark.parametrize(("args", "message"), [
    (["--ros-args", "--bogus"], "unknown ROS argument(s) after --ros-args: --bogus"),
    (["--ros-args", "-p", "output"], "malformed ROS arguments: Couldn't parse parameter override rule: '-p output'"),
    (["--ros-args", "-r"], "malformed ROS arguments"),
    (["--output", "x"], "unrecognised argument(s): --output x"),
    (["--ros-args", "-p", "storage:=zip", "-p", "output:=x"], "parameter storage: must be one of mcap, sqlite3"),
])
def test_bad_arguments_are_one_line_errors(args, message):
    result = run_main("bag_recorder_node", *args)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"error: {message}"), result.stderr
    assert result.stdout == ""


def test_help_shows_exactly_the_declared_parameters(tmp_path):
    """The help comes from the table the node declares: no parameter missing, none extra."""
    overrides = {"bag_recorder_node": {"output": str(tmp_path / "out")},
                 "bag_player_node": {"bag": str(write_bag(tmp_path / "bag", make_transitions(5)))}}
    graph = Graph()
    try:
        for module in NODES:
            node = graph.add(node_class(module)(context=graph.context, parameter_overrides=[
                Parameter(k, value=v) for k, v in overrides.get(module, {}).items()]))
            declared = set(node._parameters) - set(RCLPY_PARAMETERS)
            assert declared == {spec.name for spec in node.PARAMETERS}, module
            for spec in node.PARAMETERS:
                assert node.describe_parameter(spec.name).read_only is not spec.live
    finally:
        graph.close()
