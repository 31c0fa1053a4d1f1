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
``~/.minari/datasets``) or by its folder (the one holding ``data/``, or ``data/`` itself).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.data.bags import BagContents, BagError, read_bag, read_bags
from cq2l_ros.data.codec import CodecError, check_rows
from cq2l_ros.data.dataset import Transitions

PREFIX = "minari:"


class MinariError(BagError):
    """A Minari dataset that cannot be read or written; the message says why."""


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
        import minari
        from minari.dataset.minari_dataset import MinariDataset
    except ImportError:
        raise MinariError(f"{source}: reading Minari datasets needs the minari package (requirements.txt)") from None
    text = str(source)
    try:
        if text.startswith(PREFIX):
            return minari.load_dataset(text[len(PREFIX):])
        folder = _data_folder(source)
        if folder is None:
            raise MinariError(f"{source}: not a Minari dataset folder (no data/metadata.json)")
        return MinariDataset(folder)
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
    metadata = {"env_id": spec.id if spec is not None else None, "obs_dim": dim, "n_actions": actions,
                "episodes": len(parts), "source": "minari", "minari_dataset_id": dataset.spec.dataset_id}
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
    """Minari ``EpisodeBuffer`` of each episode; ``MinariError`` where a row's ``s'`` is not the
    next row's ``s`` inside an episode.
    """
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for index, (start, stop) in enumerate(transitions.episode_bounds()):
        obs, next_obs = transitions.obs[start:stop], transitions.next_obs[start:stop]
        broken = np.flatnonzero(np.any(next_obs[:-1] != obs[1:], axis=1))
        if broken.size:
            raise MinariError(f"episode {index}: row {start + int(broken[0])}'s next observation is not the next "
                              "row's observation; Minari keeps one observation sequence per episode")
        buffers.append(EpisodeBuffer(
            id=index,
            observations=np.concatenate([obs, next_obs[-1:]]).astype(np.float32),
            actions=transitions.actions[start:stop].copy(),
            rewards=transitions.rewards[start:stop].copy(),
            terminations=transitions.terminated[start:stop].copy(),
            truncations=transitions.truncated[start:stop].copy(),
        ))
    return buffers


def write_minari(transitions: Transitions, dataset_id: str, n_actions: int, env_id: str | None = None,
                 description: str | None = None) -> Any:
    """A new local Minari dataset ``dataset_id`` (under ``MINARI_DATASETS_PATH``) holding the
    episodes of ``transitions``; observations float32 in a ``Box``, actions ``Discrete(n_actions)``.
    """
    try:
        import gymnasium as gym
        import minari
    except ImportError:
        raise MinariError("writing Minari datasets needs the minari package (requirements.txt)") from None
    dataset_id = dataset_id[len(PREFIX):] if dataset_id.startswith(PREFIX) else dataset_id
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
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # minari's reminders to name an author, a code link ...
            return minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env_spec, observation_space=obs_space,
                action_space=action_space, algorithm_name="cq2l_ros bag",
                description=description or "Exported from a cq2l_ros rosbag2 bag of transitions.",
            )
    except Exception as err:  # an existing id, a malformed id, a write failure ...
        raise MinariError(f"minari:{dataset_id}: cannot create: {err}") from None
