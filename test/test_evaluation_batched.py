"""Policies evaluated together (``evaluate_policies``) score exactly as each alone."""

from __future__ import annotations

import numpy as np
import pytest

from cq2l_ros import protocol
from cq2l_ros.evaluation import _CartPoleBatch, evaluate_policies, evaluate_policy, make_env


def test_the_vectorised_cartpole_step_is_gymnasiums():
    env = make_env("CartPole-v0")
    env.reset(seed=0)
    batch = _CartPoleBatch(env.unwrapped)
    assert _CartPoleBatch.supports(env.unwrapped)
    rng = np.random.default_rng(3)
    # States across and beyond the thresholds, both actions.
    states = rng.uniform(-1, 1, size=(500, 4)) * np.array([3.0, 3.0, 0.3, 3.0])
    actions = rng.integers(0, 2, size=500)
    new_state, obs, terminated = batch.step(states, actions)
    for i in range(500):
        env.unwrapped.state = states[i].copy()
        env.unwrapped.steps_beyond_terminated = None
        want_obs, reward, want_terminated, _, _ = env.unwrapped.step(int(actions[i]))
        assert np.array_equal(new_state[i], env.unwrapped.state)
        assert np.array_equal(obs[i], want_obs) and obs.dtype == want_obs.dtype
        assert bool(terminated[i]) == want_terminated and reward == 1.0
    assert 0 < terminated.sum() < 500
    env.close()


def linear_policy(weights: np.ndarray):
    return lambda obs: int(np.argmax(obs @ weights))


@pytest.mark.parametrize("env_id, episodes", [("CartPole-v0", 4), ("MountainCar-v0", 1)])
def test_policies_played_together_return_what_each_returns_alone(env_id, episodes):
    env = make_env(env_id)
    dim, n_actions = env.observation_space.shape[0], env.action_space.n
    env.close()
    rng = np.random.default_rng(0)
    weights = [rng.normal(size=(dim, n_actions)) for _ in range(3)]
    seeds = [0, 7, 0]  # two policies on the same episodes
    calls = []

    def act(owners: np.ndarray, obs: np.ndarray) -> np.ndarray:
        calls.append(len(owners))
        assert np.all(np.diff(owners) >= 0)  # rows in policy order
        return np.array([linear_policy(weights[p])(o) for p, o in zip(owners.tolist(), obs)])

    together = evaluate_policies(act, env_id, seeds, episodes, protocol.VALIDATION)
    for w, seed, result in zip(weights, seeds, together):
        alone = evaluate_policy(linear_policy(w), env_id, episodes, seed, protocol.VALIDATION)
        assert result.returns == alone.returns
    assert len(calls) == max(abs(r) for res in together for r in res.returns)  # one call per step
    if env_id.startswith("CartPole"):  # the policies really differ
        assert len({tuple(r.returns) for r in together}) > 1


def test_no_policies_or_episodes():
    assert evaluate_policies(lambda o, x: np.zeros(len(o)), "CartPole-v0", []) == []
    assert [r.returns for r in evaluate_policies(lambda o, x: np.zeros(len(o)), "CartPole-v0", [1], 0)] == [[]]


def _overflowing_checkpoint(path):
    """A classical model whose weights are finite but overflow on any input (Q-values NaN)."""
    from cq2l_ros.checkpoint import Checkpoint
    from cq2l_ros.learners import Learner, make_config

    checkpoint = Learner(make_config("cql_mlp")).checkpoint(include_training_state=False)
    rng = np.random.default_rng(0)
    for arrays in checkpoint.networks.values():
        for value in arrays.values():
            value[...] = 1e300 * np.sign(rng.normal(size=value.shape))
    checkpoint.save(path)
    return Checkpoint.load(path)


@pytest.mark.parametrize("shots", [0, 50])
def test_a_greedy_policy_refuses_to_act_on_non_finite_q_values(tmp_path, shots):
    from cq2l_ros.checkpoint import GreedyPolicy
    from cq2l_ros.evaluation import policy_actor
    from cq2l_ros.learners import Learner, make_config

    policy = GreedyPolicy(Learner(make_config()).checkpoint())
    act = policy_actor(policy, shots)
    assert act(np.array([0.01, 0.0, 0.02, 0.0])) in (0, 1)
    with pytest.raises(ValueError, match="Q-values are not finite"):
        act(np.array([np.nan, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="Q-values are not finite"):
        policy.act(np.array([[0.0, 0.0, 0.0, 0.0], [np.inf, 0.0, 0.0, 0.0]]))
    overflowing = GreedyPolicy(_overflowing_checkpoint(tmp_path / "huge.json"))
    with pytest.raises(ValueError, match="Q-values are not finite"):
        overflowing.act(np.array([0.01, 0.02, 0.03, 0.04]))


def test_cq2l_evaluate_of_a_model_with_non_finite_q_values_is_a_one_line_error(tmp_path, capsys):
    from cq2l_ros.cli import main

    _overflowing_checkpoint(tmp_path / "huge.json")
    assert main(["evaluate", str(tmp_path / "huge.json"), "--env", "CartPole-v0", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cq2l evaluate: error:") and "Q-values are not finite" in err and "\n" not in err
