"""gym_bridge_node under a policy that loses, delays and restarts: pairing by construction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from rclpy.parameter import Parameter
from rosutil import Graph
from std_msgs.msg import Float32MultiArray

from cq2l_ros.nodes.common import TRANSITIONS_QOS

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from stress_bridge import OBS_DIM, FaultyPolicy, action_for, mispairings  # noqa: E402

# Margins of a quarter second: timers in a loaded test process fire up to ~0.1 s late.
TIMEOUT, GRACE = 0.05, 0.25



def start_bridge(graph: Graph, episodes: int):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    rows: list[np.ndarray] = []
    graph.node("listener").create_subscription(
        Float32MultiArray, "cq2l/transitions", lambda m: rows.append(np.asarray(m.data, dtype=np.float32)),
        TRANSITIONS_QOS)
    params = {"episodes": episodes, "timeout": TIMEOUT, "grace": GRACE, "startup_timeout": 10.0}
    bridge = graph.add(GymBridgeNode(context=graph.context,
                                     parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))
    return bridge, rows


def test_bridge_pairs_every_action_with_its_observation_despite_drops_and_delays(graph):
    # Answers 7, 21, 35, ... come within the grace, 14, 28, 42, ... after it (after the re-send).
    policy = graph.add(FaultyPolicy(drop_every=50, delay_every=7, context=graph.context,
                                    delays=(TIMEOUT + 1.5 * GRACE, TIMEOUT + GRACE / 2)))
    bridge, rows = start_bridge(graph, episodes=4)
    assert graph.spin_until(lambda: bridge.done.done(), 30), bridge.summary()
    summary = bridge.done.result()
    assert graph.spin_until(lambda: len(rows) == summary["steps"], 5)
    within = sum(d < TIMEOUT + GRACE for d in policy.delayed)
    beyond = len(policy.delayed) - within
    seen = {k: v for k, v in summary.items() if k != "returns"}, policy.received, policy.dropped, policy.delayed
    assert summary["episodes"] == 4
    assert mispairings(rows, action_for) == 0, seen
    assert policy.dropped >= 1 and within >= 1 and beyond >= 1, seen  # every kind of fault happened
    # Every re-sent copy is counted as missing, and each was due to a dropped answer or one
    # later than timeout + grace (then it, or the re-sent copy's answer, was discarded).
    assert summary["missing_answers"] == policy.resent() >= 1, seen
    assert summary["missing_answers"] <= policy.dropped + summary["discarded_answers"] + 1, seen
    assert summary["late_answers"] >= 1 and summary["discarded_answers"] >= 1  # both paths taken


def test_bridge_survives_a_policy_restarted_mid_episode(graph):
    policy = graph.add(FaultyPolicy(context=graph.context))
    bridge, rows = start_bridge(graph, episodes=2)
    # A few steps into the second episode: the policy goes away, and a new one comes.
    def into_second_episode() -> bool:
        ends = [i for i, r in enumerate(rows) if r[-2] or r[-1]]
        return bool(ends) and len(rows) >= ends[0] + 4

    assert graph.spin_until(into_second_episode, 10)
    graph.executor.remove_node(policy)
    graph.nodes.remove(policy)
    policy.destroy_node()
    graph.spin_for(2 * (TIMEOUT + GRACE))
    assert not bridge.done.done()
    graph.add(FaultyPolicy(context=graph.context))
    assert graph.spin_until(lambda: bridge.done.done(), 20), bridge.summary()
    summary = bridge.done.result()
    assert graph.spin_until(lambda: len(rows) == summary["steps"], 5)
    assert summary["episodes"] == 2 and summary["missing_answers"] >= 1
    assert mispairings(rows, action_for) == 0
    assert all(len(r) == 2 * OBS_DIM + 4 for r in rows)


def test_a_stall_of_the_bridge_does_not_make_a_timely_answer_missing(graph):
    import time

    policy = graph.add(FaultyPolicy(context=graph.context))
    bridge, rows = start_bridge(graph, episodes=2)
    # The answer to the 10th observation is published; the process stalls before the bridge
    # takes it, for longer than timeout + grace.
    assert graph.spin_until(lambda: policy.received >= 10, 10)
    time.sleep(TIMEOUT + GRACE + 0.1)
    assert graph.spin_until(lambda: bridge.done.done(), 10), bridge.summary()
    summary = bridge.done.result()
    assert graph.spin_until(lambda: len(rows) == summary["steps"], 5)
    assert summary["missing_answers"] == 0 and summary["discarded_answers"] == 0
    assert mispairings(rows, action_for) == 0
