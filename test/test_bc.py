"""Behaviour cloning: the gradient, recovery of a deterministic behaviour policy, and the
same checkpoint / policy / CLI path as every other learner."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
from cq2l_ros.data.dataset import ReplayBuffer, Transitions
from cq2l_ros.learners import Learner, cross_entropy_and_grad, make_config


def _behaviour_data(n: int, obs_dim: int, n_actions: int, seed: int) -> tuple[Transitions, np.ndarray]:
    """Observations with the action of a fixed deterministic policy: argmax of a linear map."""
    rng = np.random.default_rng(seed)
    weights = np.random.default_rng(99).normal(size=(obs_dim, n_actions))
    obs = rng.normal(size=(n, obs_dim))
    actions = np.argmax(obs @ weights, axis=1)
    done = np.zeros(n, bool)
    done[49::50] = True
    data = Transitions(obs, actions, np.ones(n), np.roll(obs, -1, axis=0), done, np.zeros(n, bool))
    return data, weights


def test_cross_entropy_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    logits, actions = rng.normal(size=(5, 3)), rng.integers(0, 3, 5)
    loss, _, grad = cross_entropy_and_grad(logits, actions)
    eps = 1e-6
    for i, j in [(0, 0), (2, 1), (4, 2)]:
        bumped = logits.copy()
        bumped[i, j] += eps
        assert (cross_entropy_and_grad(bumped, actions)[0] - loss) / eps == pytest.approx(grad[i, j], abs=1e-5)


@pytest.mark.parametrize("env_id, obs_dim, n_actions", [("CartPole-v0", 4, 2), ("MountainCar-v0", 2, 3)])
def test_bc_recovers_a_deterministic_behaviour_policy(env_id, obs_dim, n_actions):
    data, weights = _behaviour_data(4000, obs_dim, n_actions, seed=1)
    learner = Learner(make_config("bc", env_id=env_id, seed=0, batch_size=64, schedule_steps=3000))
    buffer = ReplayBuffer.of(data)
    first = learner.update(buffer.sample(learner.rng, 64)).td_loss
    for _ in range(2999):
        last = learner.update(buffer.sample(learner.rng, 64))
    assert last.td_loss < 0.2 * first  # the cross-entropy fell
    fresh = np.random.default_rng(2).normal(size=(2000, obs_dim))
    expected = np.argmax(fresh @ weights, axis=1)
    policy = GreedyPolicy(Checkpoint.from_json(learner.checkpoint().to_json()))  # served as any learner is
    agreement = np.mean(policy.act(fresh) == expected)
    assert agreement > 0.97
    assert np.array_equal(policy.act(fresh), [learner.act(o) for o in fresh])


def test_bc_resumes_exactly_and_refuses_double_q():
    data, _ = _behaviour_data(500, 4, 2, seed=3)
    buffer = ReplayBuffer.of(data)
    learner = Learner(make_config("bc", seed=4))
    for _ in range(20):
        learner.update(buffer.sample(learner.rng, 16))
    resumed = Learner.from_checkpoint(Checkpoint.from_json(learner.checkpoint().to_json()))
    assert resumed.config == learner.config and resumed.config.objective == "behavior_cloning"
    for _ in range(5):
        a, b = learner.update(buffer.sample(learner.rng, 16)), resumed.update(buffer.sample(resumed.rng, 16))
        assert a == b
    with pytest.raises(ValueError, match="double_q"):
        make_config("bc", double_q=True)


def test_cq2l_train_learner_bc(tmp_path, capsys):
    from cq2l_ros.cli import main
    from cq2l_ros.data.bags import write_bag

    data, _ = _behaviour_data(600, 4, 2, seed=5)
    bag = write_bag(tmp_path / "bag", data, metadata={"env_id": "CartPole-v0"})
    out = tmp_path / "run"
    assert main(["train", str(bag), "--learner", "bc", "--steps", "200", "--eval-every", "100",
                 "--eval-episodes", "2", "--select", "none", "--out", str(out), "--json", "--quiet"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["learner"] == "bc" and result["updates"] == 200
    checkpoint = Checkpoint.load(out / "checkpoint.json")
    assert checkpoint.metadata["learner_config"]["objective"] == "behavior_cloning"
    assert GreedyPolicy(checkpoint).act(np.zeros(4)) in (0, 1)
