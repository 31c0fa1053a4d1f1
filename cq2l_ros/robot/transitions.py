"""Transitions from a robot's logged topics, through a :class:`~cq2l_ros.robot.mapping.RobotMapping`.

Steps, for a bag (or any time-ordered stream of ``(topic, stamp_ns, msg)``):

1. Each message of an observation input is turned into its values at once; one that lacks a
   mapped joint or element, or whose values are not all finite (a sensor's NaN or infinity),
   is counted (``skipped``, the latter as ``<topic>: non-finite value``) and ignored, so the
   transitions written are always ones the package's readers accept. With several inputs the values
   are synchronised (:mod:`cq2l_ros.robot.sync`, on header stamps when every input type has a
   header, else on bag times; a zero header stamp counts as none). An observation's time is
   the bag time of the latest message of its set: the moment all of it was known. All ordering
   below uses bag times, one clock, so a robot whose header stamps run on sim time is handled too.
2. **Which command goes with observation t:** the first command logged after observation t and
   no later than observation t+1 — the command answering t, the one executed from t to t+1.
   None in that window: the pair is dropped (``no_command``); its first command farther than
   the tolerance from every action: dropped (``beyond_tolerance``); later commands in the same
   window are counted as ``superseded``.
3. ``reward`` and ``done`` are evaluated with ``x`` = observation t and ``nx`` = observation t+1.
4. Episodes: a pair across an episode-topic change (a message whose ``data`` differs from the
   previous one, or the first one after observations began) spans a reset and is dropped
   (``reset``); the last kept transition before it is marked truncated unless terminated.
   After a ``done`` pair the next pair starts at a terminal state (it spans the reset the done
   caused) and is dropped too (``reset``).

The result is the package's :class:`~cq2l_ros.data.dataset.Transitions` plus a
:class:`RobotSummary` of the counts. A mapped joint or element that appears in no message of
its topic is a :class:`~cq2l_ros.robot.mapping.MappingError` (a typo in the mapping, not a bad
message), as is a bag that yields no observation pair at all.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cq2l_ros.data.dataset import Transitions
from cq2l_ros.robot.expressions import ExpressionError
from cq2l_ros.robot.mapping import MappingError, RobotMapping, SkipMessage, stamp_ns
from cq2l_ros.robot.sync import ApproximateTimeSynchronizer


@dataclass
class RobotSummary:
    """Counts from building transitions out of a robot log."""

    messages: dict[str, int] = field(default_factory=dict)  # per mapped topic
    skipped: dict[str, int] = field(default_factory=dict)  # per "topic: field" lacking a value
    observations: int = 0  # synchronised observations
    unsynchronised: int = 0  # observation-input messages that joined no set
    commands: int = 0
    commands_matched: int = 0  # pairs whose command maps to an action
    beyond_tolerance: int = 0  # pairs dropped: command farther than the tolerance
    no_command: int = 0  # pairs dropped: no command between the two observations
    superseded: int = 0  # further commands in a window (not the executed one)
    reset: int = 0  # pairs dropped: they span an episode reset
    transitions: int = 0
    terminated: int = 0
    truncated: int = 0
    episodes: int = 0
    #: Bag time of each transition's next observation (when it was complete), int64 ns.
    times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)

    @property
    def dropped(self) -> int:
        """Observation pairs that became no transition."""
        return self.beyond_tolerance + self.no_command + self.reset

    @property
    def skipped_total(self) -> int:
        """Messages skipped because they lacked a mapped value."""
        return sum(self.skipped.values())

    def to_dict(self) -> dict[str, Any]:
        """All counts (JSON-ready)."""
        counts = {k: v for k, v in asdict(self).items() if k != "times_ns"}
        return {**counts, "dropped": self.dropped, "skipped_total": self.skipped_total}

    def line(self) -> str:
        """A one-line human summary."""
        return (f"{self.transitions} transitions in {self.episodes} episodes from {self.observations} synchronised "
                f"observations; {self.commands_matched} commands matched, {self.dropped} pairs dropped "
                f"({self.no_command} without command, {self.beyond_tolerance} beyond tolerance, {self.reset} at "
                f"resets), {self.skipped_total} messages skipped"
                + (f" ({self.non_finite_messages} with NaN or infinite values)" if self.non_finite_messages else ""))

    @property
    def non_finite_messages(self) -> int:
        """Observation messages skipped because a mapped value was NaN or infinite."""
        return sum(n for key, n in self.skipped.items() if key.endswith(NON_FINITE))


#: The ``skipped`` key of an observation message with a NaN or infinite mapped value: ``<topic>: non-finite value``.
NON_FINITE = ": non-finite value"


def mapped_topics(mapping: RobotMapping) -> dict[str, str]:
    """Every topic the mapping reads from a log -> its message type."""
    topics = {x.topic: x.type_name for x in mapping.inputs}
    topics[mapping.command.topic] = mapping.command.type_name
    if mapping.episode is not None:
        topics[mapping.episode.topic] = mapping.episode.type_name
    return topics


def build_transitions(
    messages: Iterable[tuple[str, int, Any]], mapping: RobotMapping
) -> tuple[Transitions, RobotSummary]:
    """Transitions and counts from time-ordered ``(topic, stamp_ns, msg)`` (see the module docstring)."""
    summary = RobotSummary()
    inputs = {x.topic: x for x in mapping.inputs}
    sync = ApproximateTimeSynchronizer(list(inputs), mapping.sync.queue_size, mapping.sync.slop)
    on_headers = mapping.sync_on_headers
    episode_topic = mapping.episode.topic if mapping.episode else None
    counts: Counter[str] = Counter()
    skipped: Counter[str] = Counter()
    found: Counter[tuple[str, str]] = Counter()
    obs_times: list[int] = []
    obs_values: list[np.ndarray] = []
    cmd_times: list[int] = []
    cmd_actions: list[int] = []  # -1: beyond the tolerance
    boundaries: list[int] = []
    last_episode: Any = None
    for topic, time_ns, msg in messages:
        counts[topic] += 1
        if topic in inputs:
            source = inputs[topic]
            try:
                values = source.values(msg)
            except SkipMessage as skip:
                skipped[f"{topic}: {skip.key[1] if skip.key else skip.reason}"] += 1
                continue
            if not np.all(np.isfinite(values)):  # a bag's reader refuses such rows: never write them
                skipped[f"{topic}{NON_FINITE}"] += 1
                continue
            for path in source.fields:
                found[(topic, path.text)] += 1
            stamp = (stamp_ns(msg) if on_headers else None) or time_ns  # an unstamped (zero) header: bag time
            matched = sync.add(topic, stamp, (time_ns, values))
            if matched is not None:
                obs_times.append(max(t for t, _ in matched.values()))
                obs_values.append(np.concatenate([matched[x.topic][1] for x in mapping.inputs]))
        elif topic == mapping.command.topic:
            action = mapping.nearest_action(msg)
            cmd_times.append(time_ns)
            cmd_actions.append(-1 if action is None else action)
        elif topic == episode_topic:
            value = msg.data
            if (last_episode is None and obs_times) or (last_episode is not None and value != last_episode):
                boundaries.append(time_ns)
            last_episode = value
    summary.messages = {t: counts[t] for t in mapped_topics(mapping)}
    summary.skipped = dict(skipped)
    summary.observations = len(obs_times)
    summary.commands = len(cmd_times)
    summary.unsynchronised = sum(counts[t] for t in inputs) - summary.skipped_total - sync.matched * len(inputs)
    _check_fields_seen(mapping, counts, found, skipped)
    if len(obs_times) < 2:
        raise MappingError(f"only {len(obs_times)} synchronised observation(s): no transition can be formed "
                           f"(messages per topic: {summary.messages})")
    return _pair(mapping, summary, obs_times, obs_values, cmd_times, cmd_actions, boundaries)


def _check_fields_seen(mapping: RobotMapping, counts: Counter, found: Counter, skipped: Counter) -> None:
    for i, source in enumerate(mapping.inputs):
        if not counts[source.topic]:
            continue
        for j, path in enumerate(source.fields):
            if not found[(source.topic, path.text)] and skipped[f"{source.topic}: {path.text}"]:
                raise MappingError(f"observation.inputs[{i}].fields[{j}]: {path.text!r} is in none of the "
                                   f"{counts[source.topic]} messages on {source.topic}")


def _pair(mapping: RobotMapping, summary: RobotSummary, obs_times: list[int], obs_values: list[np.ndarray],
          cmd_times: list[int], cmd_actions: list[int], boundaries: list[int]) -> tuple[Transitions, RobotSummary]:
    order = np.argsort(np.asarray(obs_times), kind="stable")
    times = np.asarray(obs_times, dtype=np.int64)[order]
    values = np.asarray(obs_values, dtype=np.float64)[order]
    cmd_order = np.argsort(np.asarray(cmd_times, dtype=np.int64), kind="stable")
    ctimes = np.asarray(cmd_times, dtype=np.int64)[cmd_order]
    cactions = np.asarray(cmd_actions, dtype=np.int64)[cmd_order]
    btimes = np.sort(np.asarray(boundaries, dtype=np.int64))
    obs, next_obs = values[:-1], values[1:]
    n = obs.shape[0]
    env = mapping.expression_env(obs, next_obs)
    try:
        rewards = mapping.reward.evaluate(env, n)
    except ExpressionError as err:
        raise MappingError(f"reward: {err}") from None
    try:
        done = mapping.done.evaluate_bool(env, n) if mapping.done is not None else np.zeros(n, bool)
    except ExpressionError as err:
        raise MappingError(f"done: {err}") from None
    # The executed command of pair t: the first command in (times[t], times[t+1]].
    first = np.searchsorted(ctimes, times[:-1], side="right")
    after = np.searchsorted(ctimes, times[1:], side="right")
    has_command = first < after
    crosses = np.searchsorted(btimes, times[:-1], side="right") < np.searchsorted(btimes, times[1:], side="right")
    keep: list[int] = []
    actions: list[int] = []
    truncated: list[bool] = []
    for t in range(n):
        if crosses[t] or (t > 0 and done[t - 1]):
            summary.reset += 1
            if crosses[t] and keep and not done[keep[-1]]:
                truncated[-1] = True
            continue
        if not has_command[t]:
            summary.no_command += 1
            continue
        summary.superseded += int(after[t] - first[t] - 1)
        action = int(cactions[first[t]])
        if action < 0:
            summary.beyond_tolerance += 1
            continue
        summary.commands_matched += 1
        keep.append(t)
        actions.append(action)
        truncated.append(False)
    index = np.asarray(keep, dtype=np.int64)
    result = Transitions(
        obs=obs[index], actions=np.asarray(actions, dtype=np.int64), rewards=rewards[index],
        next_obs=next_obs[index], terminated=done[index], truncated=np.asarray(truncated, dtype=bool),
    )
    summary.times_ns = times[1:][index]
    summary.transitions = len(result)
    summary.terminated = int(result.terminated.sum())
    summary.truncated = int(result.truncated.sum())
    summary.episodes = len(result.episode_bounds())
    return result, summary


def read_robot_bag(path: str | os.PathLike, mapping: RobotMapping | str | os.PathLike) -> tuple[Transitions, RobotSummary]:
    """Transitions from a robot bag (any ``ros2 bag record`` bag holding the mapped topics).

    ``mapping`` is a :class:`RobotMapping` or the path of its YAML file. ``BagError`` for the
    bag, ``MappingError`` for the mapping (both one line).
    """
    from cq2l_ros.robot.bags import read_messages

    if not isinstance(mapping, RobotMapping):
        mapping = RobotMapping.from_yaml(mapping)
    return build_transitions(read_messages(path, mapped_topics(mapping)), mapping)
