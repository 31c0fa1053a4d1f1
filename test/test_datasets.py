"""Datasets: provenance, real collection times in the bag, the collection-seed check, atomic
collection, and the study's dataset table."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from cq2l_ros import protocol
from cq2l_ros.cli import main
from cq2l_ros.data.bags import iter_bag_messages, read_bag


@pytest.fixture
def small_agent(monkeypatch):
    """The behaviour DQN with an 8-8 network: the collection logic at a test's cost."""
    from cq2l_ros import behavior

    full = behavior.behavior_learner_config
    monkeypatch.setattr(behavior, "behavior_learner_config", lambda env_id, seed=0: replace(
        full(env_id, seed), mlp_hidden=(8, 8)))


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


# ---- the study's datasets ---------------------------------------------------------------

from cq2l_ros.datasets import (  # noqa: E402
    AGENT_SUFFIX,
    agent_path,
    all_dataset_specs,
    dataset_specs,
    ensure_dataset,
    find_spec,
)


def test_every_environment_has_random_three_recipe_seeds_and_expert():
    for env_id, short, collector in [("CartPole-v0", "cartpole", "dqn"), ("Acrobot-v1", "acrobot", "dqn"),
                                     ("MountainCar-v0", "mountaincar", "energy")]:
        specs = dataset_specs(env_id)
        assert [s.name for s in specs] == [f"{short}/random"] + [f"{short}/{collector}-s{i}" for i in (1, 2, 3)] + [
            f"{short}/expert"]
        assert all(s.env_id == env_id and s.steps == 100_000 for s in specs)
        assert [s.epsilon for s in specs] == [1.0, 0.3, 0.3, 0.3, 0.05]
    specs = all_dataset_specs()
    assert len({(s.env_id, s.seed) for s in specs}) == len(specs)  # no two datasets share an episode
    assert all(0 <= s.seed < protocol.COLLECTION_END for s in specs)
    assert find_spec("cartpole/expert").source == "cartpole/dqn-s1"
    with pytest.raises(ValueError, match="unknown dataset"):
        find_spec("cartpole/nope")


def test_ensure_dataset_collects_once_with_provenance(tmp_path):
    spec = replace(find_spec("mountaincar/energy-s2"), steps=400)
    before = time.time_ns()
    path = ensure_dataset(spec, tmp_path)
    assert path == tmp_path / "mountaincar" / "energy-s2"
    contents = read_bag(path, obs_dim=2, n_actions=3)
    meta = contents.metadata
    assert len(contents.transitions) == 400
    assert meta["dataset"] == "mountaincar/energy-s2" and meta["behavior"] == "energy"
    assert meta["behavior_seed"] == 2 and meta["seed"] == 2 and meta["epsilon"] == 0.3 and meta["steps"] == 400
    assert meta["episodes"] == len(contents.transitions.episode_returns()) and meta["mean_return"] <= meta["max_return"]
    assert meta["package_version"] and meta["collection_seed_checked"] is True
    assert before <= _bag_times(path)[0]
    stamp = path.stat().st_mtime_ns
    assert ensure_dataset(spec, tmp_path) == path and path.stat().st_mtime_ns == stamp  # not collected again


def test_expert_replays_the_best_snapshot_of_its_source_agent(tmp_path, small_agent):
    spec = replace(find_spec("cartpole/expert"), steps=300)
    path = ensure_dataset(spec, tmp_path)
    source = tmp_path / "cartpole" / "dqn-s1"
    assert source.is_dir() and (tmp_path / "cartpole" / ("dqn-s1" + AGENT_SUFFIX)).is_file()
    meta = read_bag(path).metadata
    assert meta["behavior"] == "checkpoint" and meta["expert_of"] == "cartpole/dqn-s1" and meta["epsilon"] == 0.05
    assert meta["behavior_checkpoint"] == "cartpole/dqn-s1" + AGENT_SUFFIX
    source_meta = read_bag(source).metadata
    assert source_meta["best_snapshot_steps"] in {int(k) for k in source_meta["snapshot_scores"]}
    assert agent_path(find_spec("cartpole/dqn-s1"), tmp_path).is_file()


def test_an_interrupted_collection_leaves_nothing_and_is_redone(tmp_path):
    spec = replace(find_spec("cartpole/random"), steps=3000)

    def interrupt(done, total):
        if done == 2000:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ensure_dataset(spec, tmp_path, interrupt)
    assert not spec.path(tmp_path).exists()
    assert list(tmp_path.rglob("*")) in ([], [tmp_path / "cartpole"])  # no partial bag left behind
    assert len(read_bag(ensure_dataset(spec, tmp_path)).transitions) == 3000


def test_collect_saves_the_behaviour_agent_that_an_expert_replays(tmp_path, capsys, small_agent):
    agent = tmp_path / "agent.json"
    assert main(["collect", "--policy", "dqn", "--steps", "300", "--seed", "4", "--out", str(tmp_path / "dqn"),
                 "--save-agent", str(agent), "--quiet"]) == 0
    assert main(["collect", "--policy", "checkpoint", "--checkpoint", str(agent), "--epsilon", "0.05", "--steps",
                 "200", "--seed", "5", "--out", str(tmp_path / "expert"), "--quiet", "--json"]) == 0
    meta = read_bag(tmp_path / "expert").metadata
    assert meta["behavior"] == "checkpoint" and meta["epsilon"] == 0.05 and meta["behavior_seed"] == 5


def test_ensure_dataset_refuses_a_bag_collected_otherwise(tmp_path):
    spec = replace(find_spec("cartpole/random"), steps=200)
    ensure_dataset(spec, tmp_path)
    with pytest.raises(ValueError, match=r"another dataset than cartpole/random: steps 200 \(spec 300\)"):
        ensure_dataset(replace(spec, steps=300), tmp_path)
