"""Transitions from a robot's logged topics, through a :class:`~cq2l_ros.robot.mapping.RobotMapping`.

Steps, for a bag (or any time-ordered stream of ``(topic, receive_ns, msg)``; ``receive_ns`` is
the recorder's receive time):

1. **Observations.** Each message of an observation input is turned into its values at once;
   one that lacks a mapped joint or element is counted (``skipped``) and ignored. With several
   inputs the values are synchronised (:mod:`cq2l_ros.robot.sync`, on header stamps when every
   input type has a header, else on receive times; a zero header stamp counts as none).
   Observations are ordered by header stamp when every one has one, else by receive time (of
   the latest message of a set).
2. **Ticks.** Observation ``s_{t+1}`` is produced by one tick of the robot's control loop. Its
   tick time is its header stamp when every observation has one (a robot stamps its state at its
   tick); else its receive time. Stamps on another clock than the recorder's (sim time, an
   unsynchronised computer: some receive time is before its stamp, or all are more than 50 ms
   after) are moved onto it by the smallest receive-minus-stamp difference of the log
   (delivery is never negative, so the minimum is the offset plus the fastest delivery). The
   control period is the mapping's ``observation.period``, else the median spacing of tick
   times. A pair whose ticks are more than 1.5 periods apart is counted as a ``gap``: a late
   tick (a loaded robot computer; still one step) or a lost observation (two steps under the
   later command); it is kept, the log cannot tell which.
3. **Which action goes with pair t** (``s_t -> s_{t+1}``). A robot driver under zero-order hold
   runs, at each tick: take the newest command received so far (hold it if none came), apply
   it while integrating its physics over one period, publish the resulting state stamped with
   the tick. So ``s_{t+1}`` is the integration of ``s_t`` under the command held *at the tick
   that produced* ``s_{t+1}``: the latest command received before that tick. A command that
   answers ``s_t`` but arrives after that tick is applied one step later, to ``s_{t+1} ->
   s_{t+2}``, and a command that comes before it supersedes any earlier one. Hence:

   - with ``command.applied`` mapped (the robot reports what it applied), the label is that
     report: the applied field of ``s_{t+1}``'s own message (e.g. ``JointState.effort``, set at
     the tick that produced it), or the echo message of that tick (attributed like a step
     report, below); a pair without one falls back to the command topic (``applied_missing``);
   - else the newest command received (by the recorder, standing in for the driver) before the
     tick time of ``s_{t+1}``. None ever: dropped (``no_command``); older than
     ``command.hold_timeout``: dropped (``no_command``); farther than the tolerance from every
     action: dropped (``beyond_tolerance``).

   Ambiguity, reported for every log: ``windows_without_command`` (no command received between
   the two ticks: the held one is the label), ``windows_with_several`` (the newest wins, the
   others are ``superseded``), ``commands_near_tick`` (a command came within 0.25 ms, or a tenth of a period, of
   the label's tick, either side: recorder and driver may disagree on which side it was),
   ``gaps``, ``resets``; with both sources, ``label_disagreements`` counts the pairs where the
   command topic would have given another label than the applied one.
4. **Step reports** carry no tick stamp. A per-step report (a reward, an ``end`` flag, an
   applied-command echo) is published with the state of its tick: it belongs to the pair whose
   next observation was received nearest to it. With ``final_state: omitted`` the robot
   publishes the next episode's first state with the last step's reports, so that pair is the
   reset jump. A boundary message (``counter``, ``reset``), published with the new episode's
   first state or at a reset tick of its own between the two episodes' states, belongs to the
   pair whose next observation is the first received after it, or at most 1 ms before it (the
   same tick's state, taken first); one that lands on a step ``done`` calls terminal (the robot
   ticked late) marks the pair after it.
5. **Episodes.** A reset jump (a pair from one episode's last observation to the next
   episode's first) is flagged (``resets``) and is never a transition:

   - ``counter`` / ``reset`` episode topics: the pair a change of value (or a message) belongs
     to is the jump;
   - ``end`` flags, and a true ``done`` expression: the pair a true flag belongs to is the
     episode's last step. With ``final_state: published`` (the state it ends in is observed)
     it is a transition and the pair after it is the jump. With ``final_state: omitted`` that
     pair is itself the jump; the step becomes a transition whose next observation was never
     published, its ``next_obs`` the last observation in its place (a terminal step never uses
     it; a truncated one is cut there), counted in ``unobserved_next``. Its action is the
     command held at the tick one period after ``s_t``'s.

   The episode's last step is truncated when the episode has ``max_steps`` steps or lasts
   ``time_limit`` seconds, else terminal for an ``end`` flag or ``done``; an episode ended by a
   jump alone is truncated. ``reward`` and ``done`` expressions see ``x`` = observation t and
   ``nx`` = observation t+1; a reward topic gives each pair its report (none: ``no_reward``,
   dropped; several: the last, ``several_rewards``).

The result is the package's :class:`~cq2l_ros.data.dataset.Transitions` (terminated and
truncated apart) plus a :class:`RobotSummary` of the counts. A mapped joint or element that
appears in no message of its topic is a :class:`~cq2l_ros.robot.mapping.MappingError` (a typo
in the mapping, not a bad message), as is a bag that yields no observation pair at all.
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

#: A receive time at most this much after every header stamp: the robot stamps on the recorder's
#: clock (one machine's, or synchronised ones) and the difference is delivery, not a clock offset.
SAME_CLOCK_NS = 50_000_000
#: A boundary message (``counter``, ``reset``) received this much after the new episode's first
#: state still marks it (published with it, just after it).
BOUNDARY_MARGIN_NS = 1_000_000
#: A command this close to a tick (either side) may have reached the driver on the other side.
NEAR_TICK_NS = 250_000


@dataclass
class RobotSummary:
    """Counts from building transitions out of a robot log (see the module docstring)."""

    messages: dict[str, int] = field(default_factory=dict)  # per mapped topic
    skipped: dict[str, int] = field(default_factory=dict)  # per "topic: field" lacking a value
    observations: int = 0  # synchronised observations
    unsynchronised: int = 0  # observation-input messages that joined no set
    commands: int = 0
    time_base: str = ""  # "header stamps" or "receive times"
    clock_offset_ms: float | None = None  # receive minus header stamp, smallest (header stamps only)
    period_s: float = 0.0  # control period used
    period_source: str = ""  # "declared" or "estimated"
    labels_from: str = "command"  # "applied" (the robot's report) or "command" (the command topic)
    commands_matched: int = 0  # transitions labelled (from either source)
    beyond_tolerance: int = 0  # pairs dropped: command farther than the tolerance
    no_command: int = 0  # pairs dropped: no command held (none yet, or older than hold_timeout)
    superseded: int = 0  # commands replaced by a newer one before any tick applied them
    windows_without_command: int = 0  # pairs whose label is a command held from an earlier window
    windows_with_several: int = 0  # pairs with two or more commands between their ticks
    commands_near_tick: int = 0  # labels whose command came within NEAR_TICK_NS of the tick, either side
    applied_missing: int = 0  # pairs without an applied report, labelled from the command topic instead
    label_disagreements: int = 0  # pairs where the command topic gives another label than the applied one
    gaps: int = 0  # pairs whose ticks are more than 1.5 periods apart (kept)
    reset: int = 0  # pairs dropped: reset jumps (every one flagged)
    resets: int = 0  # reset jumps seen (episode boundaries inside the log)
    no_reward: int = 0  # pairs dropped: no reward report
    several_rewards: int = 0  # pairs with several reward reports (the last counts)
    unobserved_next: int = 0  # final steps whose next state was never published
    episode_ends: int = 0  # true end flags (episode topic of kind "end")
    transitions: int = 0
    terminated: int = 0
    truncated: int = 0
    episodes: int = 0
    #: Receive time of each transition's next observation (when it was complete), int64 ns.
    times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    #: Receive time of the next observation of every reset jump, int64 ns.
    reset_times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)

    @property
    def dropped(self) -> int:
        """Observation pairs that became no transition."""
        return self.beyond_tolerance + self.no_command + self.reset + self.no_reward

    @property
    def skipped_total(self) -> int:
        """Messages skipped because they lacked a mapped value."""
        return sum(self.skipped.values())

    def to_dict(self) -> dict[str, Any]:
        """All counts (JSON-ready)."""
        counts = {k: v for k, v in asdict(self).items() if k not in ("times_ns", "reset_times_ns")}
        return {**counts, "dropped": self.dropped, "skipped_total": self.skipped_total}

    def line(self) -> str:
        """A one-line human summary."""
        return (f"{self.transitions} transitions in {self.episodes} episodes ({self.terminated} terminal, "
                f"{self.truncated} truncated) from {self.observations} synchronised observations; "
                f"{self.commands_matched} labelled, {self.dropped} pairs dropped ({self.no_command} without "
                f"command, {self.beyond_tolerance} beyond tolerance, {self.reset} reset jumps"
                + (f", {self.no_reward} without reward" if self.no_reward else "")
                + f"), {self.skipped_total} messages skipped")

    def ambiguity_line(self) -> str:
        """A one-line account of how certain the action labels are."""
        applied = (f"labels from the applied command ({self.applied_missing} missing, {self.label_disagreements} "
                   "would differ by the command topic)" if self.labels_from == "applied"
                   else "labels from the command topic")
        offset = "" if self.clock_offset_ms is None else f", clock offset {self.clock_offset_ms:.3f} ms"
        return (f"{applied}, ticks on {self.time_base}{offset}, period {1000 * self.period_s:.3f} ms "
                f"({self.period_source}); windows without command {self.windows_without_command}, with several "
                f"{self.windows_with_several}, commands near a tick {self.commands_near_tick}, gaps {self.gaps}, "
                f"resets {self.resets}")


def mapped_topics(mapping: RobotMapping) -> dict[str, str]:
    """Every topic the mapping reads from a log -> its message type."""
    topics = {x.topic: x.type_name for x in mapping.inputs}
    topics[mapping.command.topic] = mapping.command.type_name
    for extra in (mapping.episode, mapping.reward_topic, mapping.command.applied):
        if extra is not None:
            topics[extra.topic] = extra.type_name
    return topics


@dataclass
class _Log:
    """What the pairing needs from a log, gathered in one pass."""

    obs_times: list[int] = field(default_factory=list)  # receive time (latest of the set)
    obs_stamps: list[int | None] = field(default_factory=list)  # header stamp (newest of the set), or None
    obs_values: list[np.ndarray] = field(default_factory=list)
    obs_applied: list[int | None] = field(default_factory=list)  # applied action in the message (-1: beyond)
    cmd_times: list[int] = field(default_factory=list)
    cmd_actions: list[int] = field(default_factory=list)  # -1: beyond the tolerance
    echo_times: list[int] = field(default_factory=list)
    echo_actions: list[int] = field(default_factory=list)
    reward_times: list[int] = field(default_factory=list)
    reward_values: list[float] = field(default_factory=list)
    episode_times: list[int] = field(default_factory=list)  # boundary messages (see _episode_events)
    episode_values: list[float] = field(default_factory=list)


def build_transitions(
    messages: Iterable[tuple[str, int, Any]], mapping: RobotMapping
) -> tuple[Transitions, RobotSummary]:
    """Transitions and counts from time-ordered ``(topic, receive_ns, msg)`` (see the module docstring)."""
    summary = RobotSummary()
    inputs = {x.topic: x for x in mapping.inputs}
    sync = ApproximateTimeSynchronizer(list(inputs), mapping.sync.queue_size, mapping.sync.slop)
    on_headers = mapping.sync_on_headers
    episode = mapping.episode
    reward = mapping.reward_topic
    applied = mapping.command.applied
    applied_in_obs = applied is not None and applied.topic in inputs
    counts: Counter[str] = Counter()
    skipped: Counter[str] = Counter()
    found: Counter[tuple[str, str]] = Counter()
    log = _Log()

    def applied_action(msg: Any) -> int:
        try:
            action = mapping.command.nearest_value(applied.value(msg))
        except SkipMessage:
            return -2  # no applied value in this message
        return -1 if action is None else action

    for topic, time_ns, msg in messages:
        counts[topic] += 1
        if topic in inputs:
            source = inputs[topic]
            try:
                values = source.values(msg)
            except SkipMessage as skip:
                skipped[f"{topic}: {skip.key[1] if skip.key else skip.reason}"] += 1
                continue
            for path in source.fields:
                found[(topic, path.text)] += 1
            header = stamp_ns(msg) if on_headers else None
            stamp = header or time_ns  # an unstamped (zero) header: receive time
            own = applied_action(msg) if applied_in_obs and topic == applied.topic else None
            matched = sync.add(topic, stamp, (time_ns, values, header or None, own))
            if matched is not None:
                log.obs_times.append(max(m[0] for m in matched.values()))
                headers = [m[2] for m in matched.values()]
                log.obs_stamps.append(max(headers) if all(h is not None for h in headers) else None)
                log.obs_values.append(np.concatenate([matched[x.topic][1] for x in mapping.inputs]))
                log.obs_applied.append(matched[applied.topic][3] if applied_in_obs else None)
            continue
        if topic == mapping.command.topic:
            action = mapping.nearest_action(msg)
            log.cmd_times.append(time_ns)
            log.cmd_actions.append(-1 if action is None else action)
        if applied is not None and not applied_in_obs and topic == applied.topic:
            action = applied_action(msg)
            if action != -2:
                log.echo_times.append(time_ns)
                log.echo_actions.append(action)
        if reward is not None and topic == reward.topic:
            try:
                log.reward_values.append(reward.value(msg))
                log.reward_times.append(time_ns)
            except SkipMessage:
                pass
        if episode is not None and topic == episode.topic:
            log.episode_times.append(time_ns)
            log.episode_values.append(float(_get_field(msg, episode.field)) if episode.field else 1.0)
    summary.messages = {t: counts[t] for t in mapped_topics(mapping)}
    summary.skipped = dict(skipped)
    summary.observations = len(log.obs_times)
    summary.commands = len(log.cmd_times)
    summary.unsynchronised = sum(counts[t] for t in inputs) - summary.skipped_total - sync.matched * len(inputs)
    _check_fields_seen(mapping, counts, found, skipped)
    if len(log.obs_times) < 2:
        raise MappingError(f"only {len(log.obs_times)} synchronised observation(s): no transition can be formed "
                           f"(messages per topic: {summary.messages})")
    return _pair(mapping, summary, log)


def _get_field(msg: Any, path: Any) -> float:
    from cq2l_ros.robot.mapping import _get

    return _get(msg, path, "episode")


def _check_fields_seen(mapping: RobotMapping, counts: Counter, found: Counter, skipped: Counter) -> None:
    for i, source in enumerate(mapping.inputs):
        if not counts[source.topic]:
            continue
        for j, path in enumerate(source.fields):
            if not found[(source.topic, path.text)] and skipped[f"{source.topic}: {path.text}"]:
                raise MappingError(f"observation.inputs[{i}].fields[{j}]: {path.text!r} is in none of the "
                                   f"{counts[source.topic]} messages on {source.topic}")


def _ticks(summary: RobotSummary, mapping: RobotMapping, recv: np.ndarray, stamps: list[int | None],
           order: np.ndarray) -> tuple[np.ndarray, float]:
    """Tick times of the observations on the recorder's clock, and the control period (seconds)."""
    if all(s is not None for s in stamps):
        header = np.asarray(stamps, dtype=np.int64)[order]
        offset = int(np.min(recv - header))
        ticks = header + offset if offset < 0 or offset > SAME_CLOCK_NS else header
        summary.time_base, summary.clock_offset_ms = "header stamps", (ticks[0] - header[0]) / 1e6
    else:
        ticks = recv.copy()
        summary.time_base = "receive times"
    if mapping.period is not None:
        period, summary.period_source = mapping.period, "declared"
    else:
        spacing = np.diff(np.sort(ticks))
        spacing = spacing[spacing > 0]
        period = float(np.median(spacing)) * 1e-9 if len(spacing) else 1.0
        summary.period_source = "estimated"
    summary.period_s = period
    return ticks, period


def _attribute(report_times: list[int], recv: np.ndarray, half_period_ns: int | None = None) -> np.ndarray:
    """The pair each report belongs to (-1 or ``len(recv) - 1``: outside the log): the one whose next
    observation was received nearest to it, or with ``half_period_ns`` the first received at or
    after the report's time minus that.
    """
    times = np.asarray(report_times, dtype=np.int64)
    if half_period_ns is not None:
        return np.searchsorted(recv, times - half_period_ns, side="left") - 1
    return _align(times, recv) - 1


#: How many observations either side of the nearest one a per-step report may be moved to.
ALIGN_BAND = 6


def _align(times: np.ndarray, recv: np.ndarray) -> np.ndarray:
    """The observation each per-step report goes with: one report per observation at most, in the
    order of both (a topic's messages keep their order), as near in receive time as that allows.

    A loaded robot computer may publish a tick's report well after its state, nearer to the next
    state than to its own; taking the nearest alone would then give that next state two reports
    and its own none. A dynamic programme over the ``ALIGN_BAND`` observations either side of the
    nearest finds the order-keeping assignment of least total time difference.
    """
    out = np.full(len(times), -1, dtype=np.int64)
    if not len(times) or len(recv) < 2:
        return out
    after = np.clip(np.searchsorted(recv, times, side="left"), 1, len(recv) - 1)
    nearest = np.where(np.abs(recv[after - 1] - times) <= np.abs(recv[after] - times), after - 1, after)
    inside = np.arange(len(times))
    out[:] = nearest
    if not len(inside):
        return out
    offsets = np.arange(-ALIGN_BAND, ALIGN_BAND + 1)
    cand = np.clip(nearest[inside][:, None] + offsets[None, :], 0, len(recv) - 1)  # (M, B)
    cost = np.abs(recv[cand] - times[inside][:, None]).astype(np.float64)
    total = cost[0].copy()
    back = np.zeros(cand.shape, dtype=np.int64)
    for i in range(1, len(inside)):
        # best predecessor ending strictly before each candidate
        allowed = cand[i - 1][None, :] < cand[i][:, None]  # (B, B)
        options = np.where(allowed, total[None, :], np.inf)
        back[i] = np.argmin(options, axis=1)
        total = options[np.arange(len(offsets)), back[i]] + cost[i]
        if not np.isfinite(total).any():  # no order-keeping way (duplicates at an edge): restart here
            total = cost[i].copy()
    k = int(np.argmin(total))
    for i in range(len(inside) - 1, -1, -1):
        out[inside[i]] = cand[i, k]
        k = int(back[i, k]) if i else k
    return out


def _command_label(mapping: RobotMapping, summary: RobotSummary, t: int, held: np.ndarray, ctimes: np.ndarray,
                   cactions: np.ndarray, deadline: np.ndarray, in_window: np.ndarray, margin: int) -> int | None:
    """The action of the command held at pair ``t``'s deadline tick (-1 beyond the tolerance, None: no
    command held), counting the window's ambiguity into ``summary``.
    """
    if held[t] < 0:
        return None
    if mapping.command.hold_timeout is not None and deadline[t] - ctimes[held[t]] > mapping.command.hold_timeout * 1e9:
        return None  # the driver's command timeout: it applied its safe command
    summary.windows_without_command += int(in_window[t] <= 0)
    summary.windows_with_several += int(in_window[t] > 1)
    summary.superseded += max(0, int(in_window[t]) - 1)
    after = held[t] + 1
    summary.commands_near_tick += int(deadline[t] - ctimes[held[t]] < margin
                                      or (after < len(ctimes) and ctimes[after] - deadline[t] < margin))
    return int(cactions[held[t]])


def _pair(mapping: RobotMapping, summary: RobotSummary, log: _Log) -> tuple[Transitions, RobotSummary]:
    recv_raw = np.asarray(log.obs_times, dtype=np.int64)
    stamped = all(x is not None for x in log.obs_stamps)
    # In the robot's order: its stamps when it gives them (a recorder may take a late one after a newer one).
    order = np.argsort(np.asarray(log.obs_stamps, dtype=np.int64) if stamped else recv_raw, kind="stable")
    recv = np.maximum.accumulate(recv_raw[order])  # monotone, for attributing reports
    values = np.asarray(log.obs_values, dtype=np.float64)[order]
    ticks, period = _ticks(summary, mapping, recv, log.obs_stamps, order)
    period_ns = int(round(period * 1e9))
    n = len(recv) - 1  # observation pairs
    obs, next_obs = values[:-1].copy(), values[1:].copy()

    # Episode events per pair (see the module docstring, step 5).
    jump = np.zeros(n, dtype=bool)
    ends = np.zeros(n, dtype=bool)  # the episode's last step (its next state published, or not)
    terminal_end = np.zeros(n, dtype=bool)  # that end is terminal unless a time limit says truncated
    omitted = mapping.episode is not None and mapping.episode.final_state == "omitted"
    episode = mapping.episode
    if episode is not None and log.episode_times:
        where = _attribute(log.episode_times, recv, None if episode.kind == "end" else BOUNDARY_MARGIN_NS)
        last: float | None = None
        for pair, value in zip(where, log.episode_values):
            marks = False
            if episode.kind == "end":
                marks = bool(value)
                summary.episode_ends += int(marks)
            elif episode.kind == "reset":
                marks = True
            else:
                marks = last is not None and value != last
                if last is None and pair >= 0:  # the first counter value after observations began
                    marks = True
                last = value
            if not marks or not 0 <= pair < n:
                continue
            if episode.kind == "end":
                ends[pair] = terminal_end[pair] = True
                if omitted:
                    jump[pair] = True
                elif pair + 1 < n:
                    jump[pair + 1] = True
            else:
                jump[pair] = True
    env = mapping.expression_env(obs, next_obs)
    if mapping.done is not None:
        try:
            done = mapping.done.evaluate_bool(env, n)
        except ExpressionError as err:
            raise MappingError(f"done: {err}") from None
        # A boundary message taken for the step into a state ``done`` calls terminal came just
        # after it (a late tick of the robot): the jump is the pair after that state.
        jump &= ~(done & ~ends)
        done &= ~jump  # a jump's next state belongs to another episode
        ends |= done
        terminal_end |= done
        jump[1:] |= done[:-1]
    # Rewards.
    reward_of = np.full(n, np.nan)
    if mapping.reward_topic is not None:
        where = _attribute(log.reward_times, recv)
        reports = Counter(int(w) for w in where if 0 <= w < n)
        summary.several_rewards = sum(1 for c in reports.values() if c > 1)
        for pair, value in zip(where, log.reward_values):
            if 0 <= pair < n:
                reward_of[pair] = value  # reports in receive order: the last one stays
    else:
        try:
            reward_of = mapping.reward.evaluate(env, n).astype(np.float64)
        except ExpressionError as err:
            raise MappingError(f"reward: {err}") from None
    # Labels from the command topic: the newest command before each pair's deadline tick.
    deadline = ticks[1:].copy()
    final_omitted = omitted & ends & jump  # final steps whose next state was never published
    deadline[final_omitted] = ticks[:-1][final_omitted] + period_ns
    cmd_order = np.argsort(np.asarray(log.cmd_times, dtype=np.int64), kind="stable")
    ctimes = np.asarray(log.cmd_times, dtype=np.int64)[cmd_order]
    cactions = np.asarray(log.cmd_actions, dtype=np.int64)[cmd_order]
    held = np.searchsorted(ctimes, deadline, side="left") - 1  # newest command received before the tick
    window_start = np.searchsorted(ctimes, ticks[:-1], side="left")
    in_window = held + 1 - window_start
    # Labels from the applied source.
    applied = mapping.command.applied
    applied_of = np.full(n, -2, dtype=np.int64)  # -2: none reported
    if applied is not None:
        summary.labels_from = "applied"
        if log.echo_times:
            where = _attribute(log.echo_times, recv)
            for pair, action in zip(where, log.echo_actions):
                if 0 <= pair < n:
                    applied_of[pair] = action
        elif log.obs_applied:
            own = np.asarray([-2 if a is None else a for a in log.obs_applied], dtype=np.int64)[order]
            applied_of[:] = own[1:]
            applied_of[final_omitted] = -2  # the failed state (and its effort) was never published
    spacing = np.diff(ticks)
    gap = (spacing > 1.5 * period_ns) & ~jump & ~final_omitted
    margin = min(NEAR_TICK_NS, period_ns // 10)
    # Episode lengths, for time limits: the steps the robot took under a command since the
    # episode began (ticks without any command, a robot waiting for its first, are no steps).
    length = {"steps": 0, "start": None}

    def truncates(t: int) -> bool:
        if episode is None:
            return False
        if episode.max_steps is not None and length["steps"] >= episode.max_steps:
            return True
        start = length["start"] if length["start"] is not None else ticks[t]
        return episode.time_limit is not None and deadline[t] - start >= episode.time_limit * 1e9 - period_ns / 2

    keep: list[int] = []
    actions: list[int] = []
    terminated: list[bool] = []
    truncated: list[bool] = []
    reset_times: list[int] = []

    def lose_end(t: int) -> None:
        """Pair ``t`` ends an episode but is no transition: the episode's last kept step is cut there."""
        if (ends[t] or jump[t]) and keep and not (terminated[-1] or truncated[-1]):
            truncated[-1] = True

    for t in range(n):
        if jump[t]:
            summary.resets += 1
            reset_times.append(int(recv[t + 1]))
            if not final_omitted[t]:
                summary.reset += 1
                lose_end(t)
                length.update(steps=0, start=None)
                continue
        summary.gaps += int(gap[t])
        label = _command_label(mapping, summary, t, held, ctimes, cactions, deadline, in_window, margin)
        action = label
        if applied is not None:
            if applied_of[t] == -2:
                summary.applied_missing += int(label is not None)
            else:
                action = int(applied_of[t])
                summary.label_disagreements += int(label is not None and action != label)
        if action is not None:  # the robot stepped under a command
            length["steps"] += 1
            if length["start"] is None:
                length["start"] = int(ticks[t])
        cut = bool(ends[t]) and truncates(t)
        if final_omitted[t]:
            length.update(steps=0, start=None)
        if action is None or action < 0 or not np.isfinite(reward_of[t]):
            if action is None:
                summary.no_command += 1
            elif action < 0:
                summary.beyond_tolerance += 1
            else:
                summary.no_reward += 1
            lose_end(t)
            continue
        summary.commands_matched += 1
        if final_omitted[t]:
            next_obs[t] = obs[t]  # never published: the last observation stands in (see the docstring)
            summary.unobserved_next += 1
        keep.append(t)
        actions.append(action)
        truncated.append(cut)
        terminated.append(bool(ends[t] and terminal_end[t]) and not cut)
    index = np.asarray(keep, dtype=np.int64)
    result = Transitions(
        obs=obs[index], actions=np.asarray(actions, dtype=np.int64), rewards=reward_of[index],
        next_obs=next_obs[index], terminated=np.asarray(terminated, dtype=bool),
        truncated=np.asarray(truncated, dtype=bool),
    )
    summary.times_ns = recv[1:][index]
    summary.reset_times_ns = np.asarray(reset_times, dtype=np.int64)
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
