"""Approximate-time synchronisation of several topics (the policy of message_filters' Python
``ApproximateTimeSynchronizer``, which is not installable here).

Each topic keeps a queue of its latest ``queue_size`` messages keyed by stamp (a message with
the stamp of one already queued replaces it; past ``queue_size`` the oldest stamp is dropped,
counted in ``dropped``). When a message arrives, every other queue is searched for stamps within
``slop`` of it, nearest first; the first combination (one message per other topic, plus the new
one) whose stamps span strictly less than ``slop`` is emitted and its messages leave their
queues (``matched`` counts sets). So a set always contains the message that completed it, two
messages exactly ``slop`` apart never match, and arrival order does not matter, only stamps:
a late message still matches the queued ones of its time. A topic that stops simply forms no
more sets; the other topics' queues keep their newest ``queue_size`` messages.
"""

from __future__ import annotations

import itertools
from collections.abc import Hashable, Sequence
from typing import Any


class ApproximateTimeSynchronizer:
    """Match messages of ``topics`` whose stamps lie within ``slop`` seconds (see the module docstring)."""

    def __init__(self, topics: Sequence[Hashable], queue_size: int, slop: float) -> None:
        if not topics:
            raise ValueError("at least one topic is needed")
        if len(set(topics)) != len(topics):
            raise ValueError(f"topics must be distinct, got {list(topics)}")
        if int(queue_size) != queue_size or queue_size < 1:
            raise ValueError(f"queue_size must be an integer >= 1, got {queue_size!r}")
        if not slop > 0:
            raise ValueError(f"slop must be > 0 seconds, got {slop!r}")
        self.topics = list(topics)
        self.queue_size = int(queue_size)
        self.slop_ns = int(round(slop * 1e9))
        self._queues: dict[Hashable, dict[int, Any]] = {t: {} for t in self.topics}
        self.matched = 0
        self.dropped = 0

    def pending(self, topic: Hashable) -> int:
        """Messages of ``topic`` queued and not yet part of a set."""
        return len(self._queues[topic])

    def add(self, topic: Hashable, stamp_ns: int, msg: Any) -> dict[Hashable, Any] | None:
        """Queue ``msg`` of ``topic`` stamped ``stamp_ns``; the matched set ``{topic: msg}`` if one forms."""
        if topic not in self._queues:
            raise KeyError(f"topic {topic!r} is not synchronised (topics: {self.topics})")
        stamp_ns = int(stamp_ns)
        mine = self._queues[topic]
        mine[stamp_ns] = msg
        while len(mine) > self.queue_size:
            del mine[min(mine)]
            self.dropped += 1
        if stamp_ns not in mine:  # older than everything kept: it was the one dropped
            return None
        candidates: list[list[int]] = []
        for other in self.topics:
            if other == topic:
                continue
            near = [s for s in self._queues[other] if abs(s - stamp_ns) <= self.slop_ns]
            if not near:
                return None
            candidates.append(sorted(near, key=lambda s: abs(s - stamp_ns)))
        for combo in itertools.product(*candidates):
            stamps = [*combo, stamp_ns]
            if max(stamps) - min(stamps) < self.slop_ns:
                others = iter(combo)
                chosen = {t: (stamp_ns if t == topic else next(others)) for t in self.topics}
                self.matched += 1
                return {t: self._queues[t].pop(s) for t, s in chosen.items()}
        return None
