"""Transition arrays, episodes and subsets, and the bounded replay buffer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def row_width(obs_dim: int) -> int:
    """Width of a transition row: ``[obs (D), action, reward, next_obs (D), terminated, truncated]``."""
    return 2 * obs_dim + 4


@dataclass
class Transitions:
    """A batch of transitions as parallel arrays (float64 observations, int64 actions)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation length D."""
        return int(self.obs.shape[1])

    @classmethod
    def empty(cls, obs_dim: int) -> Transitions:
        """No transitions, for an observation length ``obs_dim``."""
        return cls.from_rows(np.zeros((0, row_width(obs_dim))), obs_dim)

    @classmethod
    def from_rows(cls, rows: np.ndarray, obs_dim: int) -> Transitions:
        """Split rows ``(N, 2D+4)`` of the message contract into arrays (no validation)."""
        rows = np.asarray(rows, dtype=float)
        d = obs_dim
        return cls(
            obs=rows[:, :d].copy(),
            actions=rows[:, d].astype(np.int64),
            rewards=rows[:, d + 1].copy(),
            next_obs=rows[:, d + 2 : 2 * d + 2].copy(),
            terminated=rows[:, 2 * d + 2] > 0.5,
            truncated=rows[:, 2 * d + 3] > 0.5,
        )

    def to_rows(self, dtype: type = np.float32) -> np.ndarray:
        """Rows ``(N, 2D+4)`` of the message contract."""
        return np.concatenate(
            [
                self.obs,
                self.actions[:, None],
                self.rewards[:, None],
                self.next_obs,
                self.terminated[:, None],
                self.truncated[:, None],
            ],
            axis=1,
        ).astype(dtype)

    def take(self, index: np.ndarray | slice) -> Transitions:
        """The transitions at ``index``."""
        return Transitions(
            self.obs[index], self.actions[index], self.rewards[index],
            self.next_obs[index], self.terminated[index], self.truncated[index],
        )

    @staticmethod
    def concatenate(parts: list[Transitions]) -> Transitions:
        """All of ``parts`` in order (at least one part)."""
        fields = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")
        return Transitions(*(np.concatenate([getattr(p, f) for p in parts]) for f in fields))

    @staticmethod
    def join_sources(parts: list[Transitions]) -> Transitions:
        """Transitions of separate sources (bags, datasets) in order, each source but the last
        ending its final episode: an unflagged last transition is marked truncated, since one
        source's end is no step into the next. A truncation ends an episode without stopping
        the TD target's bootstrap (targets read ``terminated`` alone), so the targets are those
        of each source read alone; episode counts, returns and episode subsets respect the
        boundary.
        """
        joined = Transitions.concatenate(parts)
        ends = np.cumsum([len(p) for p in parts[:-1]], dtype=np.int64) - 1
        ends = ends[ends >= 0]  # an empty first source ends nothing
        joined.truncated[ends] |= ~joined.terminated[ends]
        return joined

    def episode_bounds(self) -> list[tuple[int, int]]:
        """``[start, stop)`` of each episode; a trailing unfinished episode counts as one."""
        ends = np.flatnonzero(self.terminated | self.truncated) + 1
        bounds, start = [], 0
        for stop in ends:
            bounds.append((start, int(stop)))
            start = int(stop)
        if start < len(self):
            bounds.append((start, len(self)))
        return bounds

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of each episode."""
        return np.array([self.rewards[a:b].sum() for a, b in self.episode_bounds()])

    def select_episodes(self, indices: list[int] | range) -> Transitions:
        """Only the episodes at ``indices`` (0-based, in episode order)."""
        bounds = self.episode_bounds()
        bad = [i for i in indices if not -len(bounds) <= i < len(bounds)]
        if bad:
            raise ValueError(f"episode index {bad[0]} out of range: the data has {len(bounds)} episodes")
        if not len(indices):
            raise ValueError("no episodes selected")
        index = np.concatenate([np.arange(*bounds[i]) for i in indices])
        return self.take(index)


class ReplayBuffer:
    """A bounded ring of transitions; the oldest are dropped past ``capacity``."""

    def __init__(self, obs_dim: int, capacity: int = 1_000_000) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.obs_dim, self.capacity = obs_dim, capacity
        self._rows = np.zeros((min(capacity, 1024), row_width(obs_dim)))
        self._size = 0
        self._next = 0
        self.total_added = 0

    def __len__(self) -> int:
        return self._size

    def _grow(self, needed: int) -> None:
        new = min(self.capacity, max(needed, 2 * self._rows.shape[0]))
        rows = np.zeros((new, self._rows.shape[1]))
        rows[: self._size] = self._rows[: self._size]
        self._rows = rows

    def add_rows(self, rows: np.ndarray) -> None:
        """Append validated rows ``(N, 2D+4)``."""
        rows = np.asarray(rows, dtype=float)
        if rows.shape[0] > self.capacity:
            rows = rows[-self.capacity :]
        count = rows.shape[0]
        if self._size < self.capacity and self._size + count > self._rows.shape[0]:
            self._grow(self._size + count)
        if self._rows.shape[0] < self.capacity:  # still filling, no wrap yet
            self._rows[self._size : self._size + count] = rows
            self._size += count
            self._next = self._size % self.capacity
        else:
            index = (self._next + np.arange(count)) % self.capacity
            self._rows[index] = rows
            self._next = int((self._next + count) % self.capacity)
            self._size = min(self.capacity, self._size + count)
        self.total_added += count

    def add(self, transitions: Transitions) -> None:
        """Append transitions."""
        self.add_rows(transitions.to_rows(np.float64))

    def sample(self, rng: np.random.Generator, batch_size: int) -> Transitions:
        """A uniform batch (with replacement)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty dataset")
        index = rng.integers(0, self._size, size=batch_size)
        return Transitions.from_rows(self._rows[index], self.obs_dim)

    def transitions(self) -> Transitions:
        """The current content (oldest first)."""
        if self._size < self.capacity or self._next == 0:
            rows = self._rows[: self._size]
        else:
            rows = np.concatenate([self._rows[self._next :], self._rows[: self._next]])
        return Transitions.from_rows(rows, self.obs_dim)

    @classmethod
    def of(cls, transitions: Transitions, capacity: int | None = None) -> ReplayBuffer:
        """A buffer holding ``transitions``."""
        buffer = cls(transitions.obs_dim, capacity or max(1, len(transitions)))
        buffer.add(transitions)
        return buffer
