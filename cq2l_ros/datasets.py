"""The study's datasets: several qualities and collectors per environment, each a bag whose
metadata says how it was made.

Per environment (``dataset_specs``):

- ``random``: uniform random actions.
- the d3rlpy recipe with three behaviour seeds (``dqn-s1`` .. ``dqn-s3``): the behaviour DQN
  (``behavior.behavior_learner_config``) trained online for the dataset's steps at constant
  epsilon 0.3, every transition kept. MountainCar's DQN data never reaches the goal, so there
  the collector is the energy heuristic at epsilon 0.3 (``energy-s1`` .. ``energy-s3``).
- ``expert``: a narrow set at epsilon 0.05. Its policy is the best snapshot of the ``dqn-s1``
  behaviour agent (snapshots every ``behavior.SNAPSHOT_EVERY`` steps, scored greedily on
  collection-range episodes, ``behavior.greedy_return``), saved beside that bag as
  ``dqn-s1.agent.json``; on MountainCar it is the energy heuristic.

Every dataset has its own collection seed (``protocol.COLLECTION_END``), so no two share an
episode. ``ensure_dataset`` collects a missing dataset; the bag is written under a temporary
name and renamed into place (``data.bags.BagWriter``), the agent file atomically
(``fileio.write_atomic``), so an interrupted collection leaves nothing that looks complete.

``python -m cq2l_ros.datasets --root DIR [NAME ...]`` collects every dataset (or the ones named)
one after another, printing one JSON line per dataset.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from cq2l_ros.envs import ENVS, env_spec
from cq2l_ros.protocol import check_collection_seed

#: Environment steps per dataset (the d3rlpy recipe's 100k).
DATASET_STEPS = 100_000
#: Behaviour seeds of the recipe's datasets.
BEHAVIOR_SEEDS = (1, 2, 3)
RECIPE_EPSILON = 0.3
EXPERT_EPSILON = 0.05
#: Collection seeds of the random and expert datasets (the recipe's use their behaviour seed).
RANDOM_SEED = 0
EXPERT_SEED = 101
#: The behaviour seed whose agent the expert replays.
EXPERT_AGENT_SEED = 1
#: File suffix of a DQN dataset's expert agent, beside its bag.
AGENT_SUFFIX = ".agent.json"


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset: ``name`` ("cartpole/dqn-s1") is its path under the datasets root.

    ``collector`` is "random", "dqn", a heuristic of ``behavior.HEURISTICS`` or "expert"
    (the agent of ``source``'s dataset, epsilon-greedy); ``behavior_seed`` seeds the behaviour
    (the agent's initialisation for "dqn" and "expert"), ``seed`` the collection (environment
    resets and epsilon draws; a data-collection seed of the protocol).
    """

    name: str
    env_id: str
    collector: str
    behavior_seed: int
    epsilon: float
    steps: int
    seed: int
    source: str | None = None

    @property
    def quality(self) -> str:
        """``random``, ``recipe`` (the d3rlpy recipe) or ``expert``."""
        return self.collector if self.collector in ("random", "expert") else "recipe"

    def path(self, root: str | os.PathLike) -> Path:
        """The bag directory of this dataset under ``root``."""
        return Path(root) / self.name

    def to_dict(self) -> dict:
        """JSON-ready."""
        return asdict(self)


def env_short_name(env_id: str) -> str:
    """"CartPole-v0" -> "cartpole": the folder of an environment's datasets."""
    env_spec(env_id)
    return env_id.split("-")[0].lower()


def recipe_collector(env_id: str) -> str:
    """The behaviour of the recipe's datasets: "dqn", or "energy" on MountainCar."""
    return "energy" if env_id == "MountainCar-v0" else "dqn"


def dataset_specs(env_id: str, steps: int = DATASET_STEPS) -> list[DatasetSpec]:
    """The datasets of ``env_id``: random, the recipe for each of ``BEHAVIOR_SEEDS``, expert."""
    short = env_short_name(env_id)
    collector = recipe_collector(env_id)
    specs = [DatasetSpec(f"{short}/random", env_id, "random", RANDOM_SEED, 1.0, steps, RANDOM_SEED)]
    for seed in BEHAVIOR_SEEDS:
        specs.append(DatasetSpec(f"{short}/{collector}-s{seed}", env_id, collector, seed, RECIPE_EPSILON, steps, seed))
    if collector == "dqn":
        specs.append(DatasetSpec(f"{short}/expert", env_id, "expert", EXPERT_AGENT_SEED, EXPERT_EPSILON, steps,
                                 EXPERT_SEED, source=f"{short}/dqn-s{EXPERT_AGENT_SEED}"))
    else:
        specs.append(DatasetSpec(f"{short}/expert", env_id, collector, EXPERT_AGENT_SEED, EXPERT_EPSILON, steps,
                                 EXPERT_SEED))
    for spec in specs:
        check_collection_seed(spec.seed)
    return specs


def all_dataset_specs(steps: int = DATASET_STEPS) -> list[DatasetSpec]:
    """``dataset_specs`` of every environment, in ``envs.ENVS`` order."""
    return [spec for env_id in ENVS for spec in dataset_specs(env_id, steps)]


def find_spec(name: str, steps: int = DATASET_STEPS) -> DatasetSpec:
    """The spec called ``name``; ``ValueError`` listing the known names otherwise."""
    specs = {spec.name: spec for spec in all_dataset_specs(steps)}
    if name not in specs:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(specs)}")
    return specs[name]


def agent_path(spec: DatasetSpec, root: str | os.PathLike) -> Path:
    """Where a DQN dataset keeps the best snapshot of its behaviour agent."""
    return spec.path(root).with_name(spec.path(root).name + AGENT_SUFFIX)


def _source_spec(spec: DatasetSpec) -> DatasetSpec:
    if spec.source is None:
        raise ValueError(f"{spec.name}: an expert dataset names the dataset whose agent it replays")
    source = next((s for s in dataset_specs(spec.env_id, spec.steps) if s.name == spec.source), None)
    if source is None or source.collector != "dqn":
        raise ValueError(f"{spec.name}: source {spec.source!r} is not a DQN dataset of {spec.env_id}")
    return source


def bag_metadata(path: str | os.PathLike) -> dict:
    """The package metadata of a bag, read without reading its messages."""
    from rosbags.rosbag2 import Reader

    from cq2l_ros.data.bags import parse_bag_metadata

    with Reader(Path(path)) as reader:
        return parse_bag_metadata(reader.storage.metadata.custom, path)


def check_matches(spec: DatasetSpec, path: str | os.PathLike) -> None:
    """``ValueError`` if the bag at ``path`` was not collected as ``spec`` says (another
    environment, behaviour, seed, epsilon or length: e.g. a quick run's bag under a full name).
    """
    meta = bag_metadata(path)
    behavior = "checkpoint" if spec.collector == "expert" else spec.collector
    wanted = {"env_id": spec.env_id, "behavior": behavior, "seed": spec.seed, "epsilon": spec.epsilon,
              "steps": spec.steps}
    wrong = {k: (meta.get(k), v) for k, v in wanted.items() if meta.get(k) != v}
    if wrong:
        found = ", ".join(f"{k} {got!r} (spec {want!r})" for k, (got, want) in wrong.items())
        raise ValueError(f"{path}: holds another dataset than {spec.name}: {found}")


def ensure_dataset(spec: DatasetSpec, root: str | os.PathLike, progress=None) -> Path:
    """The bag of ``spec`` under ``root``, collected first if it is missing (an expert's
    source dataset too). ``progress(done, total)`` is called every 1000 steps of a collection.
    ``ValueError`` if a bag is there but was collected otherwise (``check_matches``).
    """
    from cq2l_ros.behavior import collect
    from cq2l_ros.data.bags import write_bag
    from cq2l_ros.fileio import remove_stale_temporaries

    path = spec.path(root)
    agent = agent_path(spec, root)
    if path.exists():
        check_matches(spec, path)
        if spec.collector != "dqn" or agent.exists():
            return path
    policy = spec.collector
    extra: dict = {}
    if spec.collector == "expert":
        source = _source_spec(spec)
        ensure_dataset(source, root, progress)
        policy = f"checkpoint:{agent_path(source, root)}"
        extra = {"expert_of": source.name}
    made = collect(spec.env_id, spec.steps, policy, spec.seed, spec.epsilon, progress)
    meta = {**made.metadata, **extra, "dataset": spec.name, "quality": spec.quality,
            "collector_kind": spec.collector, "behavior_seed": spec.behavior_seed}
    if spec.collector == "expert":
        meta["behavior_checkpoint"] = str(agent_path(_source_spec(spec), root).relative_to(Path(root)))
    if made.expert is not None:
        remove_stale_temporaries(agent)
        made.expert.save(agent)  # atomic; before the bag, whose presence marks the dataset done
        meta["agent"] = agent.name
    if not path.exists():
        write_bag(path, made.transitions, "mcap", meta, 1, made.times_ns)
    return path


def describe(spec: DatasetSpec, root: str | os.PathLike) -> dict:
    """The spec with what its bag's metadata says (steps, episodes, returns, wall time)."""
    meta = bag_metadata(spec.path(root))
    keys = ("steps", "episodes", "mean_return", "max_return", "collection_wall_s", "package_version")
    return {**spec.to_dict(), **{k: meta.get(k) for k in keys}}


def main(argv: list[str] | None = None) -> int:
    """Collect datasets one after another (``--root``, all of them unless names are given)."""
    from cq2l_ros.threads import limit_threads

    limit_threads()
    parser = argparse.ArgumentParser(prog="python -m cq2l_ros.datasets", description=main.__doc__)
    parser.add_argument("--root", required=True, help="datasets folder")
    parser.add_argument("--steps", type=int, default=DATASET_STEPS, help=f"steps per dataset (default {DATASET_STEPS})")
    parser.add_argument("names", nargs="*", help="datasets to collect (default all)")
    args = parser.parse_args(argv)
    specs = [find_spec(n, args.steps) for n in args.names] if args.names else all_dataset_specs(args.steps)
    for spec in specs:
        start = time.perf_counter()
        ensure_dataset(spec, args.root)
        row = describe(spec, args.root)
        row["ensure_wall_s"] = round(time.perf_counter() - start, 1)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
