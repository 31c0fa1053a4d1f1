"""The launch file's parameters, as launch_ros would hand them to the nodes (launch is not installable here).

The launch file is loaded with stand-ins for the few ``launch`` / ``launch_ros`` classes it
uses; its nodes are then started as real processes with the parameters files launch_ros writes.
"""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import types
from pathlib import Path

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rosutil import Graph
from std_msgs.msg import Float32MultiArray

from cq2l_ros.data.bags import read_bag
from cq2l_ros.nodes.common import TRANSITIONS_QOS
from cq2l_ros.pipeline import pipeline_parameters
from cq2l_ros.resources import BUNDLED_BAG

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "launch" / "cq2l_pipeline.launch.py"


class Stand:
    """A stand-in launch action or substitution: keeps what it was given."""

    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(Stand):
    def perform(self, context) -> str:
        return context.launch_configurations[self.args[0]]


def launch_nodes(monkeypatch, arguments: dict[str, str], launch_file: Path = LAUNCH_FILE) -> list[dict]:
    """The keyword arguments of every ``launch_ros.actions.Node`` ``launch_file`` makes."""
    modules = {
        "launch": {"LaunchDescription": Stand},
        "launch.actions": {"DeclareLaunchArgument": Stand, "OpaqueFunction": Stand},
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration, "PythonExpression": Stand},
        "launch_ros": {},
        "launch_ros.actions": {"Node": Stand},
        "launch_ros.parameter_descriptions": {"ParameterValue": Stand},
        "ament_index_python.packages": {"get_package_share_directory": lambda _name: str(ROOT)},
    }
    for name, attrs in modules.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location(launch_file.stem.replace(".", "_"), launch_file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    entities = module.generate_launch_description().args[0]
    defaults = {e.args[0]: e.kwargs["default_value"] for e in entities
                if isinstance(e, Stand) and "default_value" in e.kwargs}
    context = types.SimpleNamespace(launch_configurations={**defaults, **arguments})
    nodes = []
    for entity in entities:
        if "function" in entity.kwargs:  # OpaqueFunction: runs once the arguments are known
            nodes += [n.kwargs for n in entity.kwargs["function"](context)]
        elif "executable" in entity.kwargs:
            nodes.append(entity.kwargs)
    return nodes


def is_plain(value) -> bool:
    """What launch_ros writes as it is: a scalar, or a non-empty list of scalars of one type."""
    scalars = (bool, int, float, str)
    if isinstance(value, list):
        return bool(value) and all(type(v) is type(value[0]) and isinstance(v, scalars) for v in value)
    return isinstance(value, scalars)


def launch_ros_params_file(values: dict, path: Path) -> Path:
    """The temporary parameters file launch_ros's ``Node`` writes for a dict of plain values.

    As launch_ros does it (utilities/evaluate_parameters.py, actions/node.py
    ``_create_params_file_from_dict``): each list is evaluated to a tuple, and the file is
    ``yaml.dump`` of ``{"/**": {"ros__parameters": values}}`` (a node with a name but no
    namespace is not "fully specified", so the key is the wildcard).
    """
    evaluated = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    path.write_text(yaml.dump({"/**": {"ros__parameters": evaluated}}, default_flow_style=False))
    return path


def test_the_launch_file_gives_each_node_plain_values_and_bags_as_a_list(monkeypatch):
    bag = str(BUNDLED_BAG)
    nodes = {n["name"]: n for n in launch_nodes(monkeypatch, {"bag": bag, "episodes": "3"})}
    assert set(nodes) == {"trainer_node", "policy_node", "gym_bridge_node"}
    values = {name: {k: v for d in node["parameters"] if isinstance(d, dict) for k, v in d.items()}
              for name, node in nodes.items()}
    assert values["trainer_node"]["bags"] == [bag]  # a list of strings, not a substitution
    assert values["gym_bridge_node"]["episodes"] == 3
    for name, node in nodes.items():
        assert all(is_plain(v) for v in values[name].values()), values[name]
        config = node["parameters"][0]  # then the environment's config file
        assert isinstance(config, str) and Path(config).name == "cartpole.yaml" and Path(config).is_file()


def test_the_trainer_of_the_pipeline_takes_no_live_transitions():
    params = pipeline_parameters(["a.mcap"])
    assert params["trainer_node"]["subscribe"] is False  # the bridge's episodes are on cq2l/transitions
    with pytest.raises(ValueError, match="at least one bag"):
        pipeline_parameters([])


def test_nodes_start_with_launch_ros_parameters_files_and_evaluation_stays_out_of_training(monkeypatch, tmp_path):
    nodes = launch_nodes(monkeypatch, {"bag": str(BUNDLED_BAG), "episodes": "2"})
    graph = Graph()
    observer = graph.node("observer")
    bridge_rows, trainer_diag = [], {}
    observer.create_subscription(Float32MultiArray, "/cq2l/transitions", lambda m: bridge_rows.append(m), TRANSITIONS_QOS)

    def on_diag(msg) -> None:
        for status in msg.status:
            if status.hardware_id == "/trainer_node":
                trainer_diag.update({kv.key: kv.value for kv in status.values})

    observer.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    procs = {}
    try:
        for node in nodes:
            config, *dicts = node["parameters"]
            files = [config] + [str(launch_ros_params_file(d, tmp_path / f"launch_params_{node['name']}"))
                                for d in dicts]
            cmd = [sys.executable, "-m", f"cq2l_ros.nodes.{node['executable']}", "--ros-args",
                   "-r", f"__node:={node['name']}"]
            for f in files:
                cmd += ["--params-file", f]
            log = open(tmp_path / f"{node['name']}.log", "w")  # noqa: SIM115 - closed with the process
            procs[node["name"]] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                    stdin=subprocess.DEVNULL), log)
        bridge = procs["gym_bridge_node"][0]
        assert graph.spin_until(lambda: bridge.poll() is not None, 120), "the bridge did not finish"
        assert bridge.returncode == 0, (tmp_path / "gym_bridge_node.log").read_text()[-2000:]
        assert graph.spin_until(lambda: "rows_received" in trainer_diag and bridge_rows, 10)
        graph.spin_for(1.2)  # one more trainer diagnostics message, after the bridge's last transition
    finally:
        for proc, log in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(15)
            log.close()
        graph.close()
    trainer_log = (tmp_path / "trainer_node.log").read_text()
    n_rows = len(read_bag(BUNDLED_BAG).transitions)
    assert f"loaded {n_rows} transitions from 1 bag(s)" in trainer_log, trainer_log[-2000:]
    assert "episode 2/2" in (tmp_path / "gym_bridge_node.log").read_text()
    assert len(bridge_rows) > 0  # the bridge published its evaluation episodes ...
    assert trainer_diag["rows_received"] == "0"  # ... and the trainer took none of them
