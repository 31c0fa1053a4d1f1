"""Datasets: provenance, real collection times in the bag, the collection-seed check, atomic
collection, and the study's dataset table."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cq2l_ros import protocol
from cq2l_ros.cli import main
from cq2l_ros.data.bags import iter_bag_messages, read_bag


def _bag_times(path) -> list[int]:
    return [stamp for stamp, _ in iter_bag_messages(path)]


def test_collect_stamps_wall_clock_times_within_the_collection(tmp_path):
    out = tmp_path / "bag"
    before = time.time_ns()
    assert main(["collect", "--env", "CartPole-v0", "--policy", "random", "--steps", "300", "--seed", "3",
                 "--rows-per-message", "7", "--out", str(out), "--quiet"]) == 0
    after = time.time_ns()
    stamps = _bag_times(out)
    assert len(stamps) == 43  # ceil(300 / 7)
    assert before <= stamps[0] and stamps[-1] <= after
    assert all(b > a for a, b in zip(stamps, stamps[1:]))  # strictly monotone
    meta = read_bag(out).metadata
    assert before <= meta["collection_start_ns"] <= stamps[0] and stamps[-1] <= meta["collection_end_ns"] <= after


def test_bag_writer_times_are_deterministic_when_given(tmp_path):
    from test_bags import make_transitions

    from cq2l_ros.data.bags import write_bag

    bag = write_bag(tmp_path / "bag", make_transitions(5), timestamps_ns=np.arange(5) * 10 + 100)
    assert _bag_times(bag) == [100, 110, 120, 130, 140]
    ticks = iter([7, 7, 9, 20, 20])  # a clock that stalls: stamps still strictly increase
    bag = write_bag(tmp_path / "clock", make_transitions(5), clock=lambda: next(ticks))
    assert _bag_times(bag) == [7, 8, 9, 20, 21]


@pytest.mark.parametrize("seed", [-1, protocol.COLLECTION_END, protocol.BASE[protocol.TEST]])
def test_collect_refuses_a_seed_outside_the_collection_range(tmp_path, capsys, seed):
    out = tmp_path / "bag"
    assert main(["collect", "--policy", "random", "--steps", "10", "--seed", str(seed), "--out", str(out),
                 "--quiet"]) == 2
    assert "data-collection seed" in capsys.readouterr().err
    assert not out.exists()
