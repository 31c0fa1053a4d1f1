"""One source of defaults: `cq2l train`, trainer_node and LearnerConfig agree on every setting."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from rclpy.parameter import Parameter

from cq2l_ros.cli import build_parser, finite_float, train_config
from cq2l_ros.learners import PRESETS, LearnerConfig, make_config, settings

CONFIG = Path(__file__).resolve().parents[1] / "config"



def trainer(graph, **values):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    overrides = [Parameter(k, value=v) for k, v in values.items()]
    return graph.add(TrainerNode(context=graph.context, parameter_overrides=overrides))


def test_cli_train_defaults_are_the_learner_config_defaults():
    parser = build_parser()
    args = parser.parse_args(["train", "BAG"])
    args.learner = args.learner or "cq2l"
    assert train_config(args, "CartPole-v0") == replace(LearnerConfig(), schedule_steps=args.steps)
    assert LearnerConfig().lr_schedule == "linear"  # the README's results were made with it
    train = next(a for a in parser._actions if a.dest == "command").choices["train"]
    flags = {a.dest: a for a in train._actions}
    for setting in settings():
        assert setting.name in flags, f"no flag for {setting.name}"
        assert flags[setting.name].type is (finite_float if setting.kind is float else setting.kind)
        if setting.default is not None:
            assert f"(default {setting.default}" in flags[setting.name].help
        if setting.choices:
            assert tuple(flags[setting.name].choices) == setting.choices
    for name in PRESETS:  # a preset's own values win over the defaults
        args = parser.parse_args(["train", "BAG", "--learner", name])
        assert train_config(args, "CartPole-v0") == make_config(name, schedule_steps=args.steps)


def test_node_declares_the_learner_config_defaults(graph):
    node = trainer(graph)
    defaults = LearnerConfig()
    for setting in settings():
        value = node.get_parameter(setting.name).value
        expected = getattr(defaults, setting.name)
        assert value == (0 if expected is None else expected), setting.name
        assert type(value) is setting.kind
        descriptor = node.describe_parameter(setting.name)
        assert descriptor.description.startswith(setting.help)
        if setting.minimum is not None:
            ranges = descriptor.integer_range or descriptor.floating_point_range
            assert ranges and ranges[0].to_value == (setting.maximum if setting.maximum is not None else ranges[0].to_value)
        if setting.choices:
            assert all(c in descriptor.additional_constraints for c in setting.choices)
    assert node.get_parameter("env_id").value == defaults.env_id
    assert node.learner.config == defaults  # max_updates 0: no schedule end, so schedule_steps 0
    assert trainer(graph, learner="cq2l_c").get_parameter("alpha").value == make_config("cq2l_c").alpha


@pytest.mark.parametrize("name", ["cartpole", "acrobot", "mountaincar"])
def test_config_files_hold_only_what_differs_per_environment(graph, name):
    tree = yaml.safe_load((CONFIG / f"{name}.yaml").read_text())
    assert set(tree) <= {"trainer_node", "gym_bridge_node"}
    params = tree["trainer_node"]["ros__parameters"]
    fresh = trainer(graph)
    for key, value in params.items():
        if key != "env_id":
            assert fresh.get_parameter(key).value != value, f"{name}.yaml: {key}: {value!r} is the default"
    node = trainer(graph, **params)  # every key is a parameter of the node
    assert node.learner.config.env_id == params["env_id"]
    assert set(tree.get("gym_bridge_node", {}).get("ros__parameters", {})) <= {"env_id"}
