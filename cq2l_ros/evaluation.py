"""Greedy rollouts in gymnasium: the paper's evaluation (mean return over 10 episodes)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: Evaluation episodes are seeded from here on, disjoint from the data-collection seeds
#: (which ``behavior`` takes below this offset).
EVAL_SEED_OFFSET = 1_000_000


def make_env(env_id: str):
    """``gymnasium.make(env_id)`` without the deprecation warning for the v0 CartPole."""
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(env_id)


@dataclass
class EvalResult:
    """Returns of greedy episodes."""

    returns: list[float]

    @property
    def mean(self) -> float:
        """Mean return."""
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        """Standard deviation of the return."""
        return float(np.std(self.returns))


def evaluate_policy(
    act: Callable[[np.ndarray], int],
    env_id: str,
    episodes: int = 10,
    seed: int = 0,
) -> EvalResult:
    """Run ``episodes`` episodes with ``act`` (observation -> action); episode i uses seed
    ``EVAL_SEED_OFFSET + seed * episodes + i``.
    """
    env = make_env(env_id)
    returns = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=EVAL_SEED_OFFSET + seed * episodes + i)
            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(int(act(np.asarray(obs, dtype=float))))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
    finally:
        env.close()
    return EvalResult(returns)
