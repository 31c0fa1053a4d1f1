"""Phase 2, choose: per training seed, each rule's (configuration, checkpoint), before any test episode."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import TYPE_CHECKING

from cq2l_ros.study.plan import RULES

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

# ---- phase 2: choose --------------------------------------------------------------------


def choose(records: Sequence[dict], configs_in_order: dict[str, list[str]]) -> list[dict]:
    """Per (learner, seed) and rule, the chosen candidate among every configuration's: the
    highest FQE among the configurations' final checkpoints (``fqe_final``), highest FQE,
    highest minus-TD, highest validation return (the oracle), or the first configuration's
    final checkpoint (``default``). Ties go to the later checkpoint, then to
    the earlier configuration. Reads nothing but the tuning records.
    """
    groups: dict[tuple[str, int], list[tuple[int, dict, dict]]] = defaultdict(list)
    for record in records:
        order = configs_in_order[record["learner"]].index(record["config"])
        for cand in record["candidates"]:
            groups[(record["learner"], record["seed"])].append((order, record, cand))
    choices = []
    for (learner, seed), items in sorted(groups.items()):
        for rule in RULES:
            if rule == "default":
                first = [it for it in items if it[0] == 0]
                best = max(first, key=lambda it: it[2]["updates"])
            elif rule == "fqe_final":  # each configuration's final checkpoint, the highest FQE among them
                finals = {}
                for it in items:
                    if it[0] not in finals or it[2]["updates"] > finals[it[0]][2]["updates"]:
                        finals[it[0]] = it
                best = max(finals.values(), key=lambda it: (_finite(it[2]["fqe"]), -it[0]))
            else:
                key = {"fqe": "fqe", "td": "td", "oracle": "validation_return"}[rule]
                best = max(items, key=lambda it: (_finite(it[2][key]), it[2]["updates"], -it[0]))
            _, record, cand = best
            choices.append({"learner": learner, "seed": seed, "rule": rule, "config": record["config"],
                            "updates": cand["updates"], "path": cand["path"], "fqe": cand["fqe"], "td": cand["td"],
                            "validation_return": cand["validation_return"]})
    return choices


def _finite(value: float) -> float:
    return value if value is not None and math.isfinite(value) else -math.inf
