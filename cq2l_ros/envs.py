"""The gym tasks' table: what differs between the three gymnasium tasks the package evaluates in.

It is the data of the task presets (``task.preset(env_id)`` builds the ``TaskSpec`` of a row);
any other task, a robot's, is a ``task.TaskSpec`` of its own. The gym code paths (evaluation,
the bridge, the behaviour agent, benchmarks) use ``env_spec``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EnvSpec:
    """What the package needs to know about one gymnasium task."""

    env_id: str
    obs_dim: int
    n_actions: int
    n_qubits: int
    observables: tuple[tuple[int, ...], ...]
    n_layers: int
    max_episode_steps: int
    #: Mean greedy return at which the task counts as solved (gymnasium's threshold).
    solved_return: float


ENVS: dict[str, EnvSpec] = {
    "CartPole-v0": EnvSpec("CartPole-v0", 4, 2, 4, ((0, 1), (2, 3)), 5, 200, 195.0),
    "Acrobot-v1": EnvSpec("Acrobot-v1", 6, 3, 6, ((0,), (1,), (2,)), 5, 500, -100.0),
    "MountainCar-v0": EnvSpec("MountainCar-v0", 2, 3, 2, ((0,), (0, 1), (1,)), 5, 200, -110.0),
}

DEFAULT_ENV = "CartPole-v0"


def env_spec(env_id: str) -> EnvSpec:
    """The table row of ``env_id``; a ``ValueError`` listing the known ids otherwise."""
    try:
        return ENVS[env_id]
    except KeyError:
        raise ValueError(f"unknown environment {env_id!r}; known: {', '.join(ENVS)}") from None
