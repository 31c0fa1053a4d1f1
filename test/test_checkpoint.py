"""The checkpoint format: round trip, atomic writes, and clear rejections."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cq2l_ros.checkpoint import Checkpoint, CheckpointError, GreedyPolicy
from cq2l_ros.learners import Learner, make_config


@pytest.fixture
def checkpoint() -> Checkpoint:
    learner = Learner(make_config("cq2l", seed=3))
    return learner.checkpoint({"dataset": "unit-test"})


def test_round_trip_is_exact(tmp_path, checkpoint):
    path = checkpoint.save(tmp_path / "model.json")
    loaded = Checkpoint.load(path)
    for name, params in checkpoint.networks.items():
        for key, value in params.items():
            np.testing.assert_array_equal(loaded.networks[name][key], value)
    assert loaded.metadata["dataset"] == "unit-test"
    assert loaded.architecture == checkpoint.architecture
    obs = np.array([0.01, 0.2, -0.03, 0.1])
    np.testing.assert_array_equal(GreedyPolicy(loaded).q_values(obs), GreedyPolicy(checkpoint).q_values(obs))
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


def test_resume_restores_training_exactly(tmp_path, checkpoint):
    from cq2l_ros.bench import random_batch

    rng = np.random.default_rng(0)
    batches = [random_batch("CartPole-v0", 16, rng) for _ in range(4)]
    original = Learner.from_checkpoint(checkpoint)
    for b in batches[:2]:
        original.update(b)
    resumed = Learner.from_checkpoint(Checkpoint.load(original.checkpoint().save(tmp_path / "c.json")))
    for b in batches[2:]:
        original.update(b)
        resumed.update(b)
    for name in original.networks:
        for key in original.networks[name].params:
            np.testing.assert_array_equal(original.networks[name].params[key], resumed.networks[name].params[key])
    assert resumed.rng.integers(1 << 30) == original.rng.integers(1 << 30)


def _mutated(checkpoint, mutate):
    obj = json.loads(checkpoint.to_json())
    mutate(obj)
    return json.dumps(obj)


def test_rejects_truncated(checkpoint):
    text = checkpoint.to_json()
    with pytest.raises(CheckpointError, match="not valid JSON"):
        Checkpoint.from_json(text[: len(text) // 2])


def test_rejects_deeply_nested_json():
    with pytest.raises(CheckpointError, match="nested too deeply"):
        Checkpoint.from_json("[" * 100_000)


def test_rejects_unknown_version(checkpoint):
    with pytest.raises(CheckpointError, match="version 99"):
        Checkpoint.from_json(_mutated(checkpoint, lambda o: o.update(version=99)))


def test_rejects_wrong_shape(checkpoint):
    def shrink(o):
        o["networks"]["A"]["phi"]["shape"] = [5, 4, 3]
        o["networks"]["A"]["phi"]["data"] = o["networks"]["A"]["phi"]["data"][:60]

    with pytest.raises(CheckpointError, match=r"networks.A.phi has shape \[5, 4, 3\], expected \[6, 4, 3\]"):
        Checkpoint.from_json(_mutated(checkpoint, shrink))


def test_rejects_nan(checkpoint):
    text = checkpoint.to_json()
    obj = json.loads(text)
    obj["networks"]["B"]["nu"]["data"][0] = float("nan")
    with pytest.raises(CheckpointError, match="non-finite"):
        Checkpoint.from_json(json.dumps(obj))  # json.dumps writes NaN, which we refuse


def test_rejects_unknown_gates_and_missing_parameters(checkpoint):
    with pytest.raises(CheckpointError, match="unknown gate order"):
        Checkpoint.from_json(_mutated(checkpoint, lambda o: o["architecture"].update(layer_gates=["RX", "CNOT"])))
    with pytest.raises(CheckpointError, match="has parameters"):
        Checkpoint.from_json(_mutated(checkpoint, lambda o: o["networks"]["A"].pop("nu")))
    with pytest.raises(CheckpointError, match="'policy'"):
        Checkpoint.from_json(_mutated(checkpoint, lambda o: o.update(policy=["C"])))


def test_rejects_unreadable_file(tmp_path):
    with pytest.raises(CheckpointError, match="cannot read"):
        Checkpoint.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_bytes(b"\x80\x81 not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        Checkpoint.load(tmp_path / "bad.json")


def test_failed_write_keeps_the_old_file(tmp_path, checkpoint, monkeypatch):
    path = checkpoint.save(tmp_path / "model.json")
    before = path.read_text()
    import cq2l_ros.checkpoint as module

    def boom(*_args):
        raise OSError("disk full")

    monkeypatch.setattr(module.os, "replace", boom)
    with pytest.raises(OSError):
        checkpoint.save(path)
    assert path.read_text() == before
    assert not list(tmp_path.glob(".*.tmp"))


def test_served_policy_equals_the_mean_of_its_networks(checkpoint):
    policy = GreedyPolicy(checkpoint)
    members = checkpoint.qfunctions()
    rng = np.random.default_rng(0)
    for obs in rng.normal(size=(20, 4)):
        expected = np.mean([members[n].q_values(obs) for n in checkpoint.policy], axis=0)
        np.testing.assert_allclose(policy.q_values(obs), expected, rtol=1e-12, atol=1e-14)
    batch = rng.normal(size=(5, 4))
    np.testing.assert_allclose(policy.q_values(batch), np.mean([members[n].q_values(batch) for n in "AB"], axis=0))
