"""Task specs: presets, derived defaults, task files, checkpoint version 2, and a 7-input
5-action task trained from a bag (cq2l train --task, trainer_node) and served over DDS.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cq2l_ros.checkpoint import Checkpoint, CheckpointError, GreedyPolicy
from cq2l_ros.envs import ENVS
from cq2l_ros.task import TaskError, TaskSpec, default_observables, preset, task_for, upload_map

DATA = Path(__file__).parent / "data"


# ---- presets and derived defaults ---------------------------------------------------------


@pytest.mark.parametrize("env_id", sorted(ENVS))
def test_presets_are_the_papers_circuits(env_id):
    from cq2l_ros.qfunctions import QuantumQ

    task, row = preset(env_id), ENVS[env_id]
    assert (task.obs_dim, task.n_actions, task.n_qubits, task.n_layers, task.observables) == (
        row.obs_dim, row.n_actions, row.n_qubits, row.n_layers, row.observables)
    assert task.gym_env_id == env_id and task.is_preset and task.scale_array() is None
    assert QuantumQ.for_task(task).architecture() == QuantumQ.for_env(env_id).architecture()


def test_derived_defaults_follow_the_documented_rules():
    task = task_for(7, 5)
    assert (task.n_qubits, task.n_layers) == (7, 5)
    assert task.observables == ((0,), (1,), (2,), (3,), (4,))
    assert task.input_scale is None and task.gym_env_id is None
    assert default_observables(3, 7) == ((0,), (1,), (2,), (0, 1), (1, 2), (0, 2), (0, 1, 2))
    wide = task_for(12, 3)  # more inputs than qubits: groups of 8 re-uploaded in turn
    assert wide.n_qubits == 8
    uploads = upload_map(12, 8, 3)
    assert uploads[0].tolist() == list(range(8)) and uploads[1].tolist() == [8, 9, 10, 11, -1, -1, -1, -1]
    assert uploads[2].tolist() == list(range(8))
    with pytest.raises(TaskError, match="9 actions need more than 2 qubits"):
        task_for(2, 9)


def test_more_inputs_than_qubits_upload_every_input_and_round_trip():
    from cq2l_ros.learners import Learner, make_config

    task = task_for(11, 3)
    learner = Learner(make_config("cq2l", env_id=task.name, task=task.to_dict()))
    obs = np.random.default_rng(0).normal(size=(4, 11))
    learner.init_from_data(obs)
    loaded = Checkpoint.from_json(learner.checkpoint().to_json())
    np.testing.assert_array_equal(GreedyPolicy(loaded).q_values(obs), learner.q_values(obs))
    moved = obs.copy()
    moved[:, 10] += 1.0  # the last input (second group) changes the answer
    assert not np.allclose(learner.q_values(moved), learner.q_values(obs))


# ---- task files -------------------------------------------------------------------------------


def test_task_file_round_trip(tmp_path):
    path = tmp_path / "task.yaml"
    path.write_text("name: arm\nobs_dim: 7\nn_actions: 5\nn_layers: 3\nencoding: arctan\n")
    task = TaskSpec.from_yaml(path)
    assert (task.name, task.n_layers, task.encoding, task.input_scale) == ("arm", 3, "arctan", None)
    assert TaskSpec.from_dict(task.to_dict()) == task
    preset_file = tmp_path / "preset.yaml"
    preset_file.write_text("preset: CartPole-v0\n")
    assert TaskSpec.from_yaml(preset_file) == preset("CartPole-v0")


@pytest.mark.parametrize(("text", "message"), [
    ("obs_dim: 7\n", "missing key 'n_actions'"),
    ("obs_dim: 7\nn_actions: 5\ncolour: red\n", "unknown key 'colour'"),
    ("obs_dim: seven\nn_actions: 5\n", "obs_dim must be an integer"),
    ("obs_dim: 7\nn_actions: 5\nn_qubits: 9\n", "n_qubits must be an integer in 1..8"),
    ("obs_dim: 7\nn_actions: 2\nobservables: [[0], [7]]\n", r"\[7\] is not a list of distinct qubits in 0..6"),
    ("obs_dim: 7\nn_actions: 2\nobservables: [[0]]\n", "one qubit list per action"),
    ("obs_dim: 7\nn_actions: 5\nencoding: cos\n", "encoding must be one of linear, arctan"),
    ("obs_dim: 2\nn_actions: 3\ninput_scale: [1, -2]\n", "input_scale must be"),
    ("obs_dim: 20\nn_actions: 2\nn_layers: 2\n", "need at least 3 layers"),
    ("obs_dim: [7\n", "not valid YAML at line"),
    ("- 7\n- 5\n", "a task must be a mapping"),
    ("preset: Pong-v0\n", "preset must be one of"),
])
def test_bad_task_files_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "task.yaml"
    path.write_text(text)
    with pytest.raises(TaskError, match=message) as info:
        TaskSpec.from_yaml(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(str(path))


def test_missing_task_file_is_a_one_line_error(tmp_path):
    with pytest.raises(TaskError, match="cannot read"):
        TaskSpec.from_yaml(tmp_path / "absent.yaml")


# ---- checkpoint versions ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cartpole_cq2l", "mountaincar_cql_mlp"])
def test_version_1_checkpoint_loads_with_identical_q_values(name):
    reference = json.loads((DATA / "checkpoint_v1_q_values.json").read_text())[name]
    path = DATA / f"checkpoint_v1_{name}.json"
    assert json.loads(path.read_text())["version"] == 1
    checkpoint = Checkpoint.load(path)
    env_id = checkpoint.metadata["env_id"]
    assert checkpoint.task == preset(env_id)
    q = GreedyPolicy(checkpoint).q_values(np.array(reference["obs"]))
    np.testing.assert_array_equal(q, np.array(reference["q_values"]))
    again = Checkpoint.from_json(checkpoint.to_json())  # rewritten as version 2
    assert json.loads(checkpoint.to_json())["version"] == 2 and again.task == checkpoint.task
    np.testing.assert_array_equal(GreedyPolicy(again).q_values(np.array(reference["obs"])), q)


def test_version_1_checkpoint_resumes():
    from cq2l_ros.learners import Learner

    learner = Learner.from_checkpoint(Checkpoint.load(DATA / "checkpoint_v1_cartpole_cq2l.json"))
    assert learner.updates == 5 and learner.task == preset("CartPole-v0")


def test_unknown_version_is_a_one_line_error():
    obj = json.loads((DATA / "checkpoint_v1_cartpole_cq2l.json").read_text())
    obj["version"] = 3
    with pytest.raises(CheckpointError, match="unsupported checkpoint version 3 .*reads versions 1, 2") as info:
        Checkpoint.from_json(json.dumps(obj), "model.json")
    assert "\n" not in str(info.value)


def test_version_2_task_must_agree_with_the_architecture():
    checkpoint = Checkpoint.load(DATA / "checkpoint_v1_cartpole_cq2l.json")
    obj = json.loads(checkpoint.to_json())
    obj["task"]["n_layers"] = 3
    with pytest.raises(CheckpointError, match="task.n_layers is 3, the architecture has 5"):
        Checkpoint.from_json(json.dumps(obj))
    obj = json.loads(checkpoint.to_json())
    del obj["task"]
    with pytest.raises(CheckpointError, match="missing 'task'"):
        Checkpoint.from_json(json.dumps(obj))
