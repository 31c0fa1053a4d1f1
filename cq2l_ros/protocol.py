"""The evaluation protocol: which environment seeds and which data each purpose may use.

Three disjoint ranges of gymnasium reset seeds, named here and nowhere else:

- ``COLLECTION``: data collection (``cq2l collect --seed``; an episode after the first
  continues the environment's own random stream, so one seed per dataset).
- ``VALIDATION``: the episodes any choice may look at (learning curves, the final figure of
  ``cq2l train``, the oracle selection a study reports beside the offline one).
- ``TEST``: the reported episodes, looked at by nothing that chooses.

Episode ``i`` of run seed ``r`` in split ``s`` is reset with ``BASE[s] + r * MAX_EPISODES + i``,
``0 <= r < MAX_RUN_SEEDS`` and ``0 <= i < MAX_EPISODES``: every (split, run seed, episode) has
its own seed whatever the episode counts, and the largest seed fits in 32 bits.

Offline selection needs data the learner did not train on: ``holdout_split`` sets aside a
fixed share of a dataset's episodes, chosen by ``HOLDOUT_SEED`` (not by the run seed), so every
run and configuration of a sweep is scored on the same held-out episodes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy is imported where used: the cq2l parser reads this module's constants
    import numpy as np

    from cq2l_ros.data.dataset import Transitions

VALIDATION = "validation"
TEST = "test"
SPLITS = (VALIDATION, TEST)

#: Episodes per (split, run seed) at most, and run seeds at most.
MAX_EPISODES = 10_000
MAX_RUN_SEEDS = 100_000
_BLOCK = MAX_EPISODES * MAX_RUN_SEEDS  # 10**9 seeds per range

#: Data-collection seeds: [0, COLLECTION_END).
COLLECTION_END = _BLOCK
#: First seed of each evaluation split.
BASE = {VALIDATION: _BLOCK, TEST: 2 * _BLOCK}

#: Share of a dataset's episodes held out for offline selection, and the seed choosing them.
HOLDOUT_FRACTION = 0.1
HOLDOUT_SEED = 20_231_111


def check_collection_seed(seed: int) -> int:
    """``seed`` if it is a data-collection seed, else ``ValueError``."""
    if not 0 <= seed < COLLECTION_END:
        raise ValueError(f"a data-collection seed must be in [0, {COLLECTION_END}), got {seed}")
    return seed


def episode_seeds(split: str, run_seed: int, episodes: int) -> list[int]:
    """Reset seeds of the first ``episodes`` episodes of run seed ``run_seed`` in ``split``.

    ``ValueError`` for an unknown split or counts outside the documented bounds. Every
    evaluation asks here (``evaluation.evaluate_policy``), so a test can watch which splits
    a code path reads.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not 0 <= run_seed < MAX_RUN_SEEDS:
        raise ValueError(f"run seed must be in [0, {MAX_RUN_SEEDS}) for evaluation, got {run_seed}")
    if not 0 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be in [0, {MAX_EPISODES}], got {episodes}")
    start = BASE[split] + run_seed * MAX_EPISODES
    return list(range(start, start + episodes))


def episode_seed(split: str, run_seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` (0-based) of ``run_seed`` in ``split``."""
    if not 0 <= episode < MAX_EPISODES:
        raise ValueError(f"episode must be in [0, {MAX_EPISODES}), got {episode}")
    return episode_seeds(split, run_seed, episode + 1)[episode]


def holdout_episodes(n_episodes: int, fraction: float = HOLDOUT_FRACTION) -> np.ndarray:
    """Sorted indices of the held-out episodes among ``n_episodes``: ``round(fraction * n)``
    of them (at least one, and at least one left to train on), chosen by ``HOLDOUT_SEED``.
    """
    import numpy as np

    if not 0.0 < fraction < 1.0:
        raise ValueError(f"the held-out fraction must be in (0, 1), got {fraction}")
    if n_episodes < 2:
        raise ValueError(f"holding out episodes needs at least 2 episodes, the data has {n_episodes}")
    count = min(n_episodes - 1, max(1, round(fraction * n_episodes)))
    rng = np.random.default_rng(HOLDOUT_SEED)
    return np.sort(rng.choice(n_episodes, size=count, replace=False))


def holdout_split(data: Transitions, fraction: float = HOLDOUT_FRACTION) -> tuple[Transitions, Transitions]:
    """``(train, held_out)``: the dataset's episodes split by ``holdout_episodes``."""
    import numpy as np

    n = len(data.episode_bounds())
    held = holdout_episodes(n, fraction)
    train = np.setdiff1d(np.arange(n), held)
    return data.select_episodes(train.tolist()), data.select_episodes(held.tolist())


def interval_estimates(scores: np.ndarray, reps: int = 2000, seed: int = 0) -> dict[str, float]:
    """Interquartile mean of ``scores`` (shape ``(runs,)`` or ``(runs, tasks)``) with its 95%
    stratified-bootstrap confidence interval, by ``rliable`` (``pip install -r
    requirements-study.txt``). Returns ``{"iqm", "ci_low", "ci_high"}``.
    """
    import numpy as np

    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError as err:
        raise RuntimeError("interval estimates need rliable: pip install -r requirements-study.txt") from err
    scores = np.asarray(scores, dtype=float)
    if scores.ndim == 1:
        scores = scores[:, None]
    # rliable resamples with numpy's global generator (its random_state no longer reaches
    # arch's bootstrap): seed it for reproducible intervals, and give the caller's state back.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        point, intervals = rly.get_interval_estimates(
            {"x": scores}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps
        )
    finally:
        np.random.set_state(saved)
    return {"iqm": float(point["x"][0]), "ci_low": float(intervals["x"][0, 0]), "ci_high": float(intervals["x"][1, 0])}


def fraction_reaching(returns: np.ndarray, threshold: float) -> float:
    """Share of runs (one mean return each) at or above ``threshold``."""
    import numpy as np

    returns = np.asarray(returns, dtype=float)
    if returns.size == 0:
        raise ValueError("no runs")
    return float(np.mean(returns >= threshold))


#: The study's goals (test episodes, IQM over 10 training seeds, on every non-random dataset):
#: per environment ``(IQM at least, every seed's return at least, share of seeds that must)``.
GOALS = {"CartPole-v0": (195.0, 190.0, 0.9), "Acrobot-v1": (-90.0, None, 0.0), "MountainCar-v0": (-125.0, None, 0.0)}


def goal_check(returns: np.ndarray, iqm: float, env_id: str) -> tuple[float | None, bool | None]:
    """``(share of seeds at the per-seed goal, whether the goal is met)`` of one rule's seeds
    (their mean test returns) with IQM ``iqm``; ``(None, None)`` for an environment without a goal.
    A goal without a per-seed part (Acrobot, MountainCar) counts the seeds at the IQM goal.
    """
    if env_id not in GOALS:
        return None, None
    goal_iqm, per_seed, share = GOALS[env_id]
    at_goal = fraction_reaching(returns, goal_iqm if per_seed is None else per_seed)
    return at_goal, bool(iqm >= goal_iqm and at_goal >= share)


def fraction_solved(returns: np.ndarray, env_id: str) -> float:
    """Share of runs reaching the task's ``solved_return`` (``envs.ENVS``)."""
    from cq2l_ros.envs import env_spec

    return fraction_reaching(returns, env_spec(env_id).solved_return)
