"""Online interaction: the DQN behaviour agent that makes offline datasets, online VQ-DQN,
and the random policy. Every transition experienced is kept, as d3rlpy's recipe does.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from cq2l_ros import __version__, protocol
from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
from cq2l_ros.data.dataset import ReplayBuffer, Transitions, row_width
from cq2l_ros.envs import env_spec
from cq2l_ros.evaluation import make_env
from cq2l_ros.learners import Learner, LearnerConfig, make_config
from cq2l_ros.task import preset


@dataclass
class OnlineConfig:
    """The interaction loop around a learner."""

    steps: int = 100_000
    epsilon: float = 0.3  # constant epsilon-greedy
    update_every: int = 1  # one update per this many interactions
    learning_starts: int = 0
    buffer_size: int = 1_000_000
    seed: int = 0


def behavior_learner_config(env_id: str, seed: int = 0) -> LearnerConfig:
    """The paper's (d3rlpy's) behaviour DQN: MLP 256-256, Adam lr 0.001, batch 32,
    target network copied every 100 updates, no double Q, no penalty.
    """
    return replace(
        make_config("vqdqn", env_id=env_id, seed=seed),
        qfunction="mlp",
        mlp_hidden=(256, 256),
        batch_size=32,
        learning_rates={"weights": 0.001},
    )


def energy_pumping(obs: np.ndarray) -> int:
    """MountainCar heuristic: push in the direction of the velocity (reaches the goal in
    about 100-120 steps from any start, where epsilon-greedy DQN data never does).
    """
    return 2 if obs[1] >= 0 else 0


#: Scripted behaviours by name, for the environments where a DQN's data is useless.
HEURISTICS: dict[str, tuple[str, Callable[[np.ndarray], int]]] = {
    "energy": ("MountainCar-v0", energy_pumping),
}


def run_online(
    learner: Learner | None,
    env_id: str,
    config: OnlineConfig,
    progress: Callable[[int, int], None] | None = None,
    act: Callable[[np.ndarray], int] | None = None,
    times_ns: np.ndarray | None = None,
) -> Transitions:
    """Interact for ``config.steps`` steps, epsilon-greedy over ``learner`` (or over the fixed
    policy ``act``; uniform random actions when both are None), updating the learner from its
    replay buffer; returns every transition experienced, in order. ``times_ns`` (length
    ``config.steps``), when given, receives the wall-clock time at which each transition ended.
    """
    if learner is not None:
        act = learner.act
    spec = env_spec(env_id)
    rng = np.random.default_rng(config.seed)
    env = make_env(env_id)
    buffer = ReplayBuffer(spec.obs_dim, config.buffer_size)
    log = np.zeros((config.steps, row_width(spec.obs_dim)))
    d = spec.obs_dim
    obs, _ = env.reset(seed=config.seed)
    try:
        for step in range(config.steps):
            if act is None or rng.random() < config.epsilon:
                action = int(rng.integers(spec.n_actions))
            else:
                action = int(act(np.asarray(obs, dtype=float)))
            next_obs, reward, terminated, truncated, _ = env.step(action)
            if times_ns is not None:
                times_ns[step] = time.time_ns()
            row = log[step]
            row[:d], row[d], row[d + 1] = obs, action, reward
            row[d + 2 : 2 * d + 2], row[2 * d + 2], row[2 * d + 3] = next_obs, terminated, truncated
            if learner is not None:
                buffer.add_rows(row[None])
                if step >= config.learning_starts and step % config.update_every == 0:
                    learner.update(buffer.sample(learner.rng, learner.config.batch_size))
            obs = next_obs
            if terminated or truncated:
                obs, _ = env.reset()
            if progress is not None and (step + 1) % 1000 == 0:
                progress(step + 1, config.steps)
    finally:
        env.close()
    return Transitions.from_rows(log, d)


#: Greedy episodes on which each snapshot of the behaviour agent is scored to pick the expert,
#: and the offset of their reset seeds inside the collection range (``protocol.COLLECTION_END``):
#: the choice never sees a validation or test episode, nor a dataset's own episodes.
EXPERT_SCORE_EPISODES = 10
EXPERT_SCORE_SEED_OFFSET = protocol.COLLECTION_END // 2
#: Environment steps between the snapshots of the behaviour agent that compete to be the expert.
SNAPSHOT_EVERY = 10_000


@dataclass
class Collection:
    """What one collection made: the transitions, their wall-clock times, the metadata to store
    with them, and (DQN only) the best snapshot of the behaviour agent, the expert.
    """

    transitions: Transitions
    times_ns: np.ndarray
    metadata: dict[str, Any]
    expert: Checkpoint | None = None
    snapshot_returns: dict[int, float] = field(default_factory=dict)


def greedy_return(act: Callable[[np.ndarray], int], env_id: str, seed: int, episodes: int) -> float:
    """Mean greedy return of ``act`` over ``episodes`` episodes reset with collection seeds
    ``EXPERT_SCORE_SEED_OFFSET + seed * episodes + i`` (never a validation or test episode).
    """
    env = make_env(env_id)
    total = 0.0
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=protocol.check_collection_seed(EXPERT_SCORE_SEED_OFFSET + seed * episodes + i))
            done = False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(int(act(np.asarray(obs, dtype=float))))
                total += float(reward)
                done = terminated or truncated
    finally:
        env.close()
    return total / episodes


def collect(
    env_id: str,
    steps: int = 100_000,
    policy: str = "dqn",
    seed: int = 0,
    epsilon: float = 0.3,
    progress: Callable[[int, int], None] | None = None,
) -> Collection:
    """An offline dataset with its provenance: ``policy`` "dqn" (the behaviour agent trained
    online, epsilon-greedy), "random", a scripted heuristic of ``HEURISTICS``, or
    "checkpoint:PATH" (a trained policy); the last two epsilon-greedy. ``seed`` must be a
    data-collection seed (``protocol.check_collection_seed``).

    For "dqn" the agent is snapshotted every ``SNAPSHOT_EVERY`` steps (and at the end); each
    snapshot's greedy policy is scored by ``greedy_return`` and the best (latest on a tie) is
    returned as ``Collection.expert``, the policy an expert dataset replays at a small epsilon.
    """
    protocol.check_collection_seed(seed)
    act = None
    if policy.startswith("checkpoint:"):  # an expert: a trained policy, epsilon-greedy
        expert = GreedyPolicy(Checkpoint.load(policy.split(":", 1)[1]))
        if expert.obs_dim != env_spec(env_id).obs_dim or expert.n_actions != env_spec(env_id).n_actions:
            raise ValueError(f"the checkpoint's model does not fit {env_id}")
        act = expert.act
    elif policy in HEURISTICS:
        heuristic_env, act = HEURISTICS[policy]
        if heuristic_env != env_id:
            raise ValueError(f"the {policy!r} behaviour is for {heuristic_env}, not {env_id}")
    elif policy not in ("dqn", "random"):
        raise ValueError(f"policy must be 'dqn', 'random' or one of {sorted(HEURISTICS)}, got {policy!r}")
    learner = Learner(behavior_learner_config(env_id, seed)) if policy == "dqn" else None
    snapshots: dict[int, Checkpoint] = {}

    def on_progress(done: int, total: int) -> None:
        if learner is not None and (done % SNAPSHOT_EVERY == 0 or done == total):
            snapshots[done] = learner.checkpoint({"behavior_steps": done}, include_training_state=False)
        if progress is not None:
            progress(done, total)

    metadata_policy = "checkpoint" if policy.startswith("checkpoint:") else policy
    config = OnlineConfig(steps=steps, epsilon=epsilon, seed=seed)
    times_ns = np.zeros(steps, dtype=np.int64)
    start_ns, start = time.time_ns(), time.perf_counter()
    transitions = run_online(learner, env_id, config, on_progress, act, times_ns)
    wall_s, end_ns = time.perf_counter() - start, time.time_ns()
    if learner is not None and steps not in snapshots:
        snapshots[steps] = learner.checkpoint({"behavior_steps": steps}, include_training_state=False)
    returns = transitions.episode_returns()
    metadata = {
        "env_id": env_id,
        "obs_dim": env_spec(env_id).obs_dim,
        "task": preset(env_id).to_dict(),  # the bag-metadata task: a trainer needs no --env
        "behavior": metadata_policy,
        "collector": f"cq2l_ros {__version__}",
        "package_version": __version__,
        "steps": steps,
        "epsilon": 1.0 if policy == "random" else epsilon,
        "seed": seed,
        "behavior_seed": seed,
        "env_seed": seed,
        "collection_seed_range": [0, protocol.COLLECTION_END],
        "collection_seed_checked": True,
        "episodes": int(len(returns)),
        "mean_return": float(np.mean(returns)) if len(returns) else None,
        "max_return": float(np.max(returns)) if len(returns) else None,
        "collection_start_ns": start_ns,
        "collection_end_ns": end_ns,
        "collection_wall_s": round(wall_s, 3),
    }
    if learner is not None:
        metadata["behavior_config"] = learner.config.to_dict()
    if metadata_policy == "checkpoint":
        metadata["behavior_checkpoint"] = policy.split(":", 1)[1]
    best, scores = None, {}
    if snapshots:
        for done, snap in sorted(snapshots.items()):
            scores[done] = greedy_return(GreedyPolicy(snap).act, env_id, seed, EXPERT_SCORE_EPISODES)
        best_steps = max(scores, key=lambda k: (scores[k], k))
        best = snapshots[best_steps]
        best.metadata.update({"greedy_score": scores[best_steps], "score_episodes": EXPERT_SCORE_EPISODES})
        metadata["snapshot_scores"] = {str(k): v for k, v in scores.items()}
        metadata["best_snapshot_steps"] = best_steps
    return Collection(transitions, times_ns, metadata, best, scores)


def collect_dataset(
    env_id: str,
    steps: int = 100_000,
    policy: str = "dqn",
    seed: int = 0,
    epsilon: float = 0.3,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[Transitions, dict]:
    """``collect`` returning only the transitions and the metadata to store with them."""
    made = collect(env_id, steps, policy, seed, epsilon, progress)
    return made.transitions, made.metadata
