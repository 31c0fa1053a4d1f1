"""A new `cq2l train` run on a gym preset starts from its environment's config/<env>.yaml: flags
given win, the learner preset's own settings are kept, and a resumed run keeps its checkpoint's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cq2l_ros.cli import build_parser, main, train_config
from cq2l_ros.data.bags import write_bag
from cq2l_ros.data.dataset import Transitions
from cq2l_ros.qpu_study import config_train_flags
from cq2l_ros.study import learner_base_flags


def _config(*argv: str):
    args = build_parser().parse_args(["train", "bag", *argv])
    args.learner = args.learner or "cq2l"
    return train_config(args, args.env), args


def test_mountaincar_run_takes_alpha_lambda_and_steps_from_its_config():
    config, args = _config("--env", "MountainCar-v0")
    assert (config.alpha, config.lambda_init, config.encoding, config.schedule_steps) == (4.0, "data", "linear", 60000)
    assert args.steps == 60000
    assert args.environment_settings == {"alpha": 4.0, "lambda_init": "data", "schedule_steps": 60000}
    config, args = _config("--env", "MountainCar-v0", "--alpha", "1", "--steps", "50")
    assert (config.alpha, config.lambda_init, config.schedule_steps) == (1.0, "data", 50)
    assert args.environment_settings == {"lambda_init": "data"}


def test_learner_preset_settings_are_not_overridden_by_the_environment():
    from cq2l_ros.learners import environment_settings

    config, _ = _config("--env", "MountainCar-v0", "--learner", "cq2l_c")
    assert (config.alpha, config.lambda_init, config.schedule_steps) == (0.0, "data", 60000)
    assert environment_settings("bc", "Acrobot-v1") == {"encoding": "arctan", "schedule_steps": 20000}
    # The study's flags follow the same rule.
    flags = config_train_flags("MountainCar-v0")[2:]
    assert learner_base_flags("cq2l_c", flags) == ["--lambda-init", "data"]
    assert learner_base_flags("cq2l", flags) == flags


def test_other_environments_and_tasks():
    config, _ = _config("--env", "CartPole-v0")
    assert (config.alpha, config.lambda_init, config.schedule_steps) == (0.25, "one", 30000)
    config, _ = _config("--env", "Acrobot-v1")
    assert (config.alpha, config.encoding, config.schedule_steps) == (4.0, "arctan", 20000)
    config, _ = _config("--env", "Acrobot-v1", "--encoding", "linear")
    assert config.encoding == "linear"


def test_task_file_is_unaffected(tmp_path):
    for name in ("my_robot", "MountainCar-v0"):  # a MountainCar of 3 layers is no preset
        task = tmp_path / f"{name}.yaml"
        task.write_text(f"name: {name}\nobs_dim: 2\nn_actions: 3\nn_layers: 3\n")
        config, args = _config("--task", str(task))
        assert (config.alpha, config.lambda_init, config.schedule_steps) == (0.25, "one", 20000)
        assert args.steps == 20000 and args.environment_settings == {}


@pytest.fixture
def mountaincar_bag(tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    obs = np.column_stack([rng.uniform(-1.2, 0.6, n), rng.uniform(-0.07, 0.07, n)])
    done = np.zeros(n, bool)
    done[19::20] = True
    data = Transitions(obs, rng.integers(0, 3, n), -np.ones(n), np.roll(obs, -1, axis=0), done, np.zeros(n, bool))
    return write_bag(tmp_path / "bag", data, metadata={"env_id": "MountainCar-v0"})


def test_train_reports_the_settings_and_a_resumed_run_keeps_its_checkpoints(mountaincar_bag, tmp_path, capsys):
    out = tmp_path / "run"
    common = [str(mountaincar_bag), "--select", "none", "--eval-every", "100", "--eval-episodes", "1",
              "--out", str(out), "--json", "--quiet"]
    assert main(["train", *common, "--steps", "4", "--alpha", "1"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["alpha"] == 1.0 and summary["updates"] == 4
    assert summary["environment_settings"] == {"lambda_init": "data"}
    assert summary["environment_config"].endswith("mountaincar.yaml")
    assert "cq2l train: settings from config/mountaincar.yaml: lambda_init data" in captured.err
    # Resumed: a flag not given keeps the checkpoint's value, not the config's.
    assert main(["train", *common, "--resume", "--steps", "6"]) == 0
    captured = capsys.readouterr()
    resumed = json.loads(captured.out)
    assert resumed["alpha"] == 1.0 and resumed["updates"] == 6
    assert resumed["changed_on_resume"] == ["schedule_steps 4 -> 6"]
    assert resumed["environment_settings"] == {} and "settings from" not in captured.err
    # Without --steps, the checkpoint's run length.
    assert main(["train", *common, "--resume"]) == 0
    resumed = json.loads(capsys.readouterr().out)
    assert resumed["updates"] == 6 and resumed["changed_on_resume"] == []
