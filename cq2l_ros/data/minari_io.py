"""Minari datasets (Farama's offline-RL format) in and out: local datasets with a 1-D ``Box``
observation space and a ``Discrete`` action space.

A Minari episode holds ``T + 1`` observations and ``T`` actions, rewards, terminations and
truncations; a bag holds ``T`` transition rows ``[s, a, r, s', terminated, truncated]`` and
marks an episode's end by its flags. So every episode's steps, flags and order are kept
exactly, and values too wherever they are float32-representable: bags store float32
(Minari's classic-control observations are float32 already; float64 rewards such as 1.0 or
-1.0 are exact; other float64 values are rounded to float32 in a bag).

What cannot be kept is refused with a reason: an episode that ends with neither flag set
before the last episode (a bag would join it to the next), a flag set before an episode's
last step, and, going to Minari, a row whose ``s'`` is not the next row's ``s`` within an
episode (Minari stores one observation sequence per episode).

A dataset is named ``minari:ID`` (looked up under ``MINARI_DATASETS_PATH``, default
``~/.minari/datasets``) or by its folder (the one holding ``data/``, or ``data/`` itself). An
ID has Minari's form ``(namespace/)name-vN`` and so always names a folder inside the datasets
folder (``dataset_folder``).

A dataset of an environment the package cannot evaluate in, but whose observations, actions
and dynamics are those of one it can (``COMPATIBLE_ENVS``: CartPole-v1 is CartPole-v0 with a
500-step limit), is read with that environment's task; its own id stays in the metadata.

An export carries the bag's provenance (its metadata, under ``provenance``), a description
built from it, the author and code fields Minari asks for, and, for the gym tasks, D4RL-style
reference scores (``reference_scores``).
"""

from __future__ import annotations

import os
import shutil
import warnings
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros import __version__
from cq2l_ros.data.bags import BagContents, BagError, read_bag, read_bags
from cq2l_ros.data.codec import CodecError, check_rows
from cq2l_ros.data.dataset import Transitions
from cq2l_ros.envs import ENVS

PREFIX = "minari:"
#: The form of a dataset id, as Minari parses it (the version is required: Minari's listing needs it).
ID_FORM = "(namespace/)name-vN, e.g. cartpole/mine-v0 (letters, digits, _ and -; no dots)"

#: Gym ids the package cannot evaluate in -> the environment with the same observations, actions
#: and dynamics, and what differs.
COMPATIBLE_ENVS: dict[str, tuple[str, str]] = {
    "CartPole-v1": ("CartPole-v0", "CartPole-v1 is CartPole-v0's environment (same observations, actions and "
                    "dynamics) with a 500-step time limit instead of 200, so validation episodes end at 200 steps"),
}

#: Expert reference return per gym task, and where it comes from.
REFERENCE_MAX_SCORES: dict[str, tuple[float, str]] = {
    "CartPole-v0": (200.0, "the most a CartPole-v0 episode can return (its 200-step limit)"),
    "Acrobot-v1": (ENVS["Acrobot-v1"].solved_return, "gymnasium's solved threshold of Acrobot-v1"),
    "MountainCar-v0": (ENVS["MountainCar-v0"].solved_return, "gymnasium's solved threshold of MountainCar-v0"),
}
#: Episodes of the uniform-random policy whose mean return is the minimum reference score.
REFERENCE_RANDOM_EPISODES = 100

#: Who and what an export names by default (Minari's author, author_email, code_permalink).
DEFAULT_AUTHOR = "cq2l_ros maintainers"
DEFAULT_AUTHOR_EMAIL = "maintainers@cq2l-ros.invalid"
DEFAULT_CODE_PERMALINK = f"cq2l_ros {__version__}: cq2l_ros/behavior.py (collection), cq2l_ros/data/minari_io.py (export)"


class MinariError(BagError):
    """A Minari dataset that cannot be read or written; the message says why."""


def _datasets_root() -> Path:
    """Minari's local datasets folder (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)."""
    from minari.storage.datasets_root_dir import get_dataset_path

    return Path(get_dataset_path())


def dataset_folder(dataset_id: str) -> tuple[str, Path]:
    """``(id, folder)`` of a dataset id (``minari:`` optional) in the local datasets folder;
    ``MinariError`` naming the expected form unless the id has Minari's form
    ``(namespace/)name-vN``, which keeps it inside that folder (no ``..``, no absolute path).
    """
    try:
        from minari.dataset.minari_dataset import DATASET_ID_RE
    except ImportError:
        raise MinariError(f"{dataset_id}: Minari datasets need the minari package (requirements.txt)") from None
    text = dataset_id[len(PREFIX):] if dataset_id.startswith(PREFIX) else dataset_id
    match = DATASET_ID_RE.fullmatch(text)
    # Minari's namespace pattern lets "a//b" through; an empty part would name another folder.
    if match is None or match.group("version") is None or "" in text.split("/"):
        shown = dataset_id if dataset_id.isprintable() and len(dataset_id) <= 200 else repr(dataset_id[:200])
        raise MinariError(f"{shown}: not a Minari dataset id; expected {ID_FORM}")
    return text, _datasets_root() / text


def _data_folder(source: str | os.PathLike) -> Path | None:
    """The ``data`` folder of a dataset given as a path, or None if ``source`` is not one."""
    path = Path(source)
    for candidate in (path / "data", path):
        if (candidate / "metadata.json").is_file():
            return candidate
    return None


def is_minari_source(source: str | os.PathLike) -> bool:
    """True for ``minari:ID`` and for the folder of a local Minari dataset."""
    return str(source).startswith(PREFIX) or _data_folder(source) is not None


def load_minari(source: str | os.PathLike) -> Any:
    """The ``minari.MinariDataset`` of ``minari:ID`` or a dataset folder."""
    try:
        from minari.dataset.minari_dataset import MinariDataset
    except ImportError:
        raise MinariError(f"{source}: reading Minari datasets needs the minari package (requirements.txt)") from None
    text = str(source)
    try:
        if text.startswith(PREFIX):
            dataset_id, folder = dataset_folder(text)
            if not (folder / "data").is_dir():
                raise MinariError(f"{source}: no local Minari dataset {dataset_id} in {_datasets_root()} "
                                  "(MINARI_DATASETS_PATH; `minari list local` lists them)")
            return MinariDataset(folder / "data")
        found = _data_folder(source)
        if found is None:
            raise MinariError(f"{source}: not a Minari dataset folder (no data/metadata.json)")
        return MinariDataset(found)
    except MinariError:
        raise
    except Exception as err:  # minari raises FileNotFoundError, ValueError, KeyError, OSError ...
        raise MinariError(f"{source}: cannot open as a Minari dataset: {err}") from None


def _spaces(dataset: Any, source: str) -> tuple[int, int]:
    """``(obs_dim, n_actions)`` of a dataset with a 1-D Box observation and a Discrete action space."""
    from gymnasium import spaces

    obs_space, act_space = dataset.observation_space, dataset.action_space
    if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
        raise MinariError(f"{source}: observation space {obs_space} is not a 1-D Box")
    if not isinstance(act_space, spaces.Discrete) or int(act_space.start) != 0:
        raise MinariError(f"{source}: action space {act_space} is not Discrete(n) starting at 0")
    return int(obs_space.shape[0]), int(act_space.n)


def read_minari(source: str | os.PathLike, obs_dim: int | None = None, n_actions: int | None = None) -> BagContents:
    """Every episode of a Minari dataset as transitions (float64 arrays), in episode order,
    with metadata like a bag's (``env_id`` when the dataset's environment is known).
    """
    dataset = load_minari(source)
    source = str(source)
    dim, actions = _spaces(dataset, source)
    if obs_dim is not None and dim != obs_dim:
        raise MinariError(f"{source}: observations have {dim} values, the environment {obs_dim}")
    parts = []
    episodes = list(dataset.iterate_episodes())
    for index, episode in enumerate(episodes):
        obs = np.asarray(episode.observations, dtype=np.float64)
        steps = len(episode.rewards)
        terminated = np.asarray(episode.terminations, dtype=bool)
        truncated = np.asarray(episode.truncations, dtype=bool)
        ends = terminated | truncated
        if steps == 0:
            continue
        if obs.shape != (steps + 1, dim):
            raise MinariError(f"{source}: episode {episode.id} has observations of shape {obs.shape}, "
                              f"expected {(steps + 1, dim)}")
        if ends[:-1].any():
            raise MinariError(f"{source}: episode {episode.id} is terminated or truncated before its last step")
        if not ends[-1] and index < len(episodes) - 1:
            raise MinariError(f"{source}: episode {episode.id} ends with neither termination nor truncation; "
                              "in a bag it would run into the next episode")
        parts.append(Transitions(obs[:-1], np.asarray(episode.actions, dtype=np.int64).reshape(steps),
                                 np.asarray(episode.rewards, dtype=np.float64), obs[1:].copy(), terminated, truncated))
    if not parts:
        raise MinariError(f"{source}: the dataset holds no steps")
    transitions = Transitions.concatenate(parts)
    try:
        check_rows(transitions.to_rows(np.float64), dim, n_actions if n_actions is not None else actions)
    except CodecError as err:
        raise MinariError(f"{source}: {err}") from None
    spec = dataset.spec.env_spec
    env_id = spec.id if spec is not None else None
    metadata = {"env_id": env_id, "obs_dim": dim, "n_actions": actions,
                "episodes": len(parts), "source": "minari", "minari_dataset_id": dataset.spec.dataset_id}
    if env_id in COMPATIBLE_ENVS:
        from cq2l_ros.task import preset

        task_env, note = COMPATIBLE_ENVS[env_id]
        if (ENVS[task_env].obs_dim, ENVS[task_env].n_actions) == (dim, actions):
            metadata.update(task=preset(task_env).to_dict(), task_note=f"trained as {task_env}: {note}")
    return BagContents(transitions, metadata, messages=0, storage="minari")


def read_datasets(sources: list[str | os.PathLike], obs_dim: int | None = None,
                  n_actions: int | None = None) -> BagContents:
    """Transitions of bags and Minari datasets, in the order given (metadata of the first),
    each source's last episode ending with it (``Transitions.join_sources``); only bags: ``read_bags``.
    """
    if not any(map(is_minari_source, sources)):
        return read_bags(sources, obs_dim, n_actions)
    parts = [read_minari(s, obs_dim, n_actions) if is_minari_source(s) else read_bag(s, obs_dim, n_actions)
             for s in sources]
    dims = {p.transitions.obs_dim for p in parts}
    if len(dims) > 1:
        raise BagError(f"datasets disagree on the observation length: {sorted(dims)}")
    return BagContents(Transitions.join_sources([p.transitions for p in parts]), parts[0].metadata,
                       sum(p.messages for p in parts), parts[0].storage)


def episode_buffers(transitions: Transitions) -> list[Any]:
    """Minari ``EpisodeBuffer`` of each episode (an unfinished last one ends truncated);
    ``MinariError`` where a row's ``s'`` is not the next row's ``s`` inside an episode.
    """
    from minari.data_collector import EpisodeBuffer

    buffers = []
    bounds = transitions.episode_bounds()
    for index, (start, stop) in enumerate(bounds):
        obs, next_obs = transitions.obs[start:stop], transitions.next_obs[start:stop]
        broken = np.flatnonzero(np.any(next_obs[:-1] != obs[1:], axis=1))
        if broken.size:
            raise MinariError(f"episode {index}: row {start + int(broken[0])}'s next observation is not the next "
                              "row's observation; Minari keeps one observation sequence per episode")
        truncations = transitions.truncated[start:stop].copy()
        # An unfinished last episode is cut off: truncated, as Minari's DataCollector marks it.
        truncations[-1] |= not transitions.terminated[stop - 1]
        buffers.append(EpisodeBuffer(
            id=index,
            observations=np.concatenate([obs, next_obs[-1:]]).astype(np.float32),
            actions=transitions.actions[start:stop].copy(),
            rewards=transitions.rewards[start:stop].copy(),
            terminations=transitions.terminated[start:stop].copy(),
            truncations=truncations,
        ))
    return buffers


def reference_scores(env_id: str | None) -> dict[str, Any]:
    """D4RL-style reference scores of a gym task (``{}`` for others): ``ref_min_score``, the mean
    return of ``REFERENCE_RANDOM_EPISODES`` uniform-random episodes (test-split seeds of run
    seed 0, actions from ``numpy.random.default_rng(0)``), and ``ref_max_score`` from
    ``REFERENCE_MAX_SCORES``; with a note saying where each comes from.
    """
    if env_id not in REFERENCE_MAX_SCORES:
        return {}
    expert, expert_note = REFERENCE_MAX_SCORES[env_id]
    return {"ref_min_score": _random_return(env_id), "ref_max_score": float(expert),
            "reference_scores_note": f"ref_min_score: mean return of {REFERENCE_RANDOM_EPISODES} uniform-random "
            f"episodes (cq2l_ros test-split seeds of run seed 0); ref_max_score: {expert_note}"}


@cache
def _random_return(env_id: str) -> float:
    from cq2l_ros import protocol
    from cq2l_ros.evaluation import evaluate_policy

    rng = np.random.default_rng(0)
    n_actions = ENVS[env_id].n_actions
    result = evaluate_policy(lambda obs: int(rng.integers(n_actions)), env_id, REFERENCE_RANDOM_EPISODES, 0,
                             protocol.TEST)
    return float(np.mean(result.returns))


def describe_bag(metadata: dict[str, Any], env_id: str | None, transitions: Transitions) -> tuple[str, str]:
    """``(algorithm_name, description)`` of a bag's data from its metadata (``behavior``,
    ``epsilon``, ``seed``, ... as ``behavior.collect`` and ``datasets.ensure_dataset`` write them).
    """
    behaviour = metadata.get("collector_kind") or metadata.get("behavior")
    epsilon = metadata.get("epsilon")
    algorithm = str(behaviour) if behaviour else "unknown behaviour"
    if behaviour and behaviour != "random" and isinstance(epsilon, (int, float)):
        algorithm += f", epsilon-greedy (epsilon {epsilon:g})"
    episodes = len(transitions.episode_bounds())
    returns = transitions.episode_returns()
    parts = [f"{env_id or 'Unnamed-environment'} transitions collected by cq2l_ros",
             f"behaviour: {algorithm}"]
    for key, label in (("dataset", "dataset"), ("seed", "collection seed"), ("behavior_seed", "behaviour seed"),
                       ("expert_of", "replaying the best agent of"), ("package_version", "cq2l_ros version")):
        if metadata.get(key) is not None:
            parts.append(f"{label} {metadata[key]}")
    parts.append(f"{len(transitions)} steps in {episodes} episodes, return mean {float(np.mean(returns)):.1f}, "
                 f"max {float(np.max(returns)):.1f}")
    text = "; ".join(parts) + (". Exported from a rosbag2 bag of transitions; the bag's metadata is under "
                               "'provenance'. A last episode cut off by the end of collection is marked truncated.")
    return algorithm, text


def new_dataset_folder(dataset_id: str) -> tuple[str, Path]:
    """``dataset_folder`` of an id that names no dataset yet; ``MinariError`` otherwise."""
    dataset_id, folder = dataset_folder(dataset_id)
    if folder.exists():
        raise MinariError(f"{PREFIX}{dataset_id}: {folder} exists already; choose another name or version")
    return dataset_id, folder


def write_minari(transitions: Transitions, dataset_id: str, n_actions: int, env_id: str | None = None,
                 provenance: dict[str, Any] | None = None, description: str | None = None,
                 author: str = DEFAULT_AUTHOR, author_email: str = DEFAULT_AUTHOR_EMAIL,
                 code_permalink: str = DEFAULT_CODE_PERMALINK) -> Any:
    """A new local Minari dataset ``dataset_id`` (under ``MINARI_DATASETS_PATH``) holding the
    episodes of ``transitions``; observations float32 in a ``Box``, actions ``Discrete(n_actions)``.

    ``provenance`` (the bag's metadata) is kept under the dataset metadata's ``provenance`` and
    gives the algorithm name and, unless ``description`` is given, the description; gym tasks
    get ``reference_scores``. The id is checked before anything is written, and a failed write
    leaves no folder behind.
    """
    try:
        import gymnasium as gym
        import minari
    except ImportError:
        raise MinariError("writing Minari datasets needs the minari package (requirements.txt)") from None
    dataset_id, folder = new_dataset_folder(dataset_id)
    provenance = dict(provenance or {})
    buffers = episode_buffers(transitions)
    env_spec = None
    if env_id is not None:
        try:
            env_spec = gym.spec(env_id)
        except gym.error.Error:
            env_spec = None  # not a registered environment: the spaces alone describe the data
    # A known environment brings its own spaces; otherwise an unbounded float32 Box.
    obs_space = None if env_spec else gym.spaces.Box(-np.inf, np.inf, (transitions.obs_dim,), np.float32)
    action_space = None if env_spec else gym.spaces.Discrete(n_actions)
    algorithm, described = describe_bag(provenance, env_id, transitions)
    scores = reference_scores(env_id) if env_spec is not None else {}
    note = scores.pop("reference_scores_note", None)
    # The first folder this write creates (the dataset's, or a new namespace's): removed on failure.
    root = _datasets_root()
    created = folder
    while created.parent != root and not created.parent.exists():
        created = created.parent
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # minari's reminder to name an evaluation environment
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env_spec, observation_space=obs_space, action_space=action_space,
                algorithm_name=algorithm, author=author, author_email=author_email,
                code_permalink=code_permalink, description=description or described, **scores,
            )
            extra = {"provenance": provenance}
            if note is not None:
                extra["reference_scores_note"] = note
            dataset.storage.update_metadata(extra)
        return dataset
    except BaseException as err:  # a write failure, an interrupt ...: nothing half-written stays
        shutil.rmtree(created, ignore_errors=True)
        if not isinstance(err, Exception):
            raise
        raise MinariError(f"{PREFIX}{dataset_id}: cannot create: {err}") from None
