"""The study's plan: its learners, datasets, environments and parts, and the runs of a part."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

SEEDS = tuple(range(10))
TEST_EPISODES = 100
#: Candidate checkpoints per run (the final one and evenly spaced earlier ones).
CANDIDATES = 5
#: Validation episodes per curve point (the oracle rule reads these).
EVAL_EPISODES = 10
EVAL_POINTS = 20
#: Bootstrap resamples of each summary CI (rliable's default).
BOOTSTRAP_REPS = 2000

#: Selection rules: the offline criteria, the oracle and no selection at all. The headline,
#: ``fqe_final`` (FQE picks the configuration, each run serves its final checkpoint), was chosen
#: over ``fqe`` (FQE also picks the checkpoint) and ``default`` on validation returns of CartPole's
#: ``dqn-s1``, ``dqn-s2`` and ``random`` parts only (README, "Learning results").
RULES = ("fqe_final", "fqe", "td", "oracle", "default")
HEADLINE_RULE = "fqe_final"

#: The paper's reported numbers (Cheng et al., AAAI 2023), shown beside ours.
PAPER = {("CartPole-v0", "cq2l"): 184.0, ("CartPole-v0", "vqdqn"): 40.0}

Config = tuple[tuple[str, str], ...]  # (cq2l train flag, value) pairs


def config_label(config: Config) -> str:
    """A short name of a configuration, e.g. ``alpha-1.0`` (``base`` for none)."""
    return "_".join(f"{flag.lstrip('-')}-{value}" for flag, value in config) or "base"


@dataclass(frozen=True)
class LearnerPlan:
    """One learner row of the study: how it trains and its tuning grid (first = its default)."""

    name: str
    configs: tuple[Config, ...]
    kind: str = "cq2l"  # "cq2l": cq2l train --learner NAME; "d3rlpy": peers.d3rlpy_cql
    group: str = "quantum"  # the part it runs in (parts stay within two hours)

    def grid(self, base_flags: Sequence[str] = ()) -> tuple[Config, ...]:
        """The configurations on an environment whose ``config/*.yaml`` gives ``base_flags``, its
        default first: an α grid starts with the environment's α (Acrobot's and MountainCar's
        4.0), and an entry repeating the environment's own input setting (Acrobot's arctan
        encoding, MountainCar's λ from data) is swapped for the other value, so no two
        configurations train the same thing. Without ``base_flags`` (CartPole) the grid as written.
        """
        base = dict(zip(base_flags[::2], base_flags[1::2]))
        configs = [tuple((flag, _OTHER_VALUE[flag][value]) if base.get(flag) == value and flag in _OTHER_VALUE
                         else (flag, value) for flag, value in config) for config in self.configs]
        own = [c for c in configs if c and all(base.get(flag) == value for flag, value in c)]
        return tuple(own + [c for c in configs if c not in own])

    def grid_labels(self, base_flags: Sequence[str] = ()) -> list[str]:
        """``config_label`` of every configuration of ``grid(base_flags)``, in its order (the
        order ``choose`` reads: the default first).
        """
        return [config_label(c) for c in self.grid(base_flags)]


#: The other value of each two-valued input setting of the grids.
_OTHER_VALUE = {"--encoding": {"linear": "arctan", "arctan": "linear"}, "--lambda-init": {"one": "data", "data": "one"}}


ALPHAS = ("0.25", "1.0", "4.0")
_ALPHA_GRID = tuple((("--alpha", a),) for a in ALPHAS)
_INPUT_GRID: tuple[Config, ...] = ((), (("--encoding", "arctan"),), (("--lambda-init", "data"),))

#: Every learner and its grid: three configurations each (the same tuning budget).
LEARNERS: tuple[LearnerPlan, ...] = (
    LearnerPlan("cq2l", _ALPHA_GRID),
    LearnerPlan("cq2l_d", _ALPHA_GRID),
    LearnerPlan("cq2l_c", _INPUT_GRID),
    LearnerPlan("vqdqn", _INPUT_GRID),
    LearnerPlan("cql_mlp", _ALPHA_GRID, group="classical"),
    LearnerPlan("cq2l_single", _ALPHA_GRID, group="single-qubit"),
    LearnerPlan("bc", tuple((("--batch-size", b),) for b in ("16", "64", "256")), group="classical"),
    # d3rlpy's update costs several times ours (torch on one thread): a part of its own.
    LearnerPlan("d3rlpy_cql", tuple((("alpha", a),) for a in ALPHAS), kind="d3rlpy", group="d3rlpy"),
)

#: The headline learner: the default study trains it on every dataset.
HEADLINE_LEARNER = "cq2l"
_QUANTUM = tuple(lp.name for lp in LEARNERS if lp.group == "quantum")
_BUT_D3RLPY = tuple(lp.name for lp in LEARNERS if lp.kind != "d3rlpy")
#: The datasets the default study runs the ablation on, and its learners there (``None``:
#: every learner); every other dataset trains ``HEADLINE_LEARNER`` alone. These are each
#: environment's last behaviour seed of the d3rlpy recipe and its expert set, which took part in
#: no choice, plus the quantum learners on CartPole ``dqn-s1`` (the batch-16 comparison).
#: d3rlpy's DiscreteCQL, whose update costs several times ours, runs on the recipe's data.
#: ``default_plan(every_learner=True)`` is every learner on every dataset (about 19 h here).
ABLATION: dict[str, tuple[str, ...] | None] = {
    "cartpole/dqn-s1": _QUANTUM, "cartpole/dqn-s3": None, "cartpole/expert": _BUT_D3RLPY,
    "acrobot/dqn-s3": None, "acrobot/expert": _BUT_D3RLPY,
    "mountaincar/energy-s3": None, "mountaincar/expert": _BUT_D3RLPY,
}


@dataclass(frozen=True)
class DatasetPlan:
    """A dataset of the study: a bag already on disk (``bag``) or one ``datasets.ensure_dataset``
    makes from ``spec``.
    """

    name: str
    env_id: str
    bag: str | None = None
    spec: Any = None
    collect: tuple[tuple[str, Any], ...] = ()  # else: ``CollectRequest`` fields of a bag made under ``root``
    learners: tuple[str, ...] | None = None  # the learners trained on it (None: the plan's every one)

    def path(self, root: Path) -> Path:
        """The bag, made first if needed."""
        if self.bag is not None:
            return Path(self.bag)
        if self.spec is None:
            bag = root / self.name.replace("/", "-")
            if not bag.exists():
                from cq2l_ros.app.collect import CollectRequest, collect
                from cq2l_ros.app.inprocess import run_quietly

                run_quietly("collect", collect, CollectRequest(env=self.env_id, out=str(bag), quiet=True,
                                                               **dict(self.collect)))
            return bag
        from cq2l_ros.datasets import ensure_dataset

        return Path(ensure_dataset(self.spec, root))


@dataclass(frozen=True)
class EnvPlan:
    """One environment: its training length, its config/*.yaml flags and its datasets."""

    env_id: str
    steps: int
    datasets: tuple[DatasetPlan, ...]
    base_flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class StudyPlan:
    """The whole study."""

    envs: tuple[EnvPlan, ...]
    learners: tuple[LearnerPlan, ...] = LEARNERS
    seeds: tuple[int, ...] = SEEDS
    eval_episodes: int = EVAL_EPISODES
    eval_points: int = EVAL_POINTS
    candidates: int = CANDIDATES
    test_episodes: int = TEST_EPISODES

    def env(self, env_id: str) -> EnvPlan:
        """The plan of environment ``env_id`` (``KeyError`` if the study has none)."""
        for env in self.envs:
            if env.env_id == env_id:
                return env
        raise KeyError(f"the study has no environment {env_id!r}")

    def dataset(self, env_id: str, name: str) -> DatasetPlan:
        """The plan of ``env_id``'s dataset ``name`` (``KeyError`` if it has none)."""
        for data in self.env(env_id).datasets:
            if data.name == name:
                return data
        raise KeyError(f"{env_id} has no dataset {name!r} in the study")

    def learner(self, name: str) -> LearnerPlan:
        """The plan of learner ``name`` (``KeyError`` if the study has none)."""
        for lp in self.learners:
            if lp.name == name:
                return lp
        raise KeyError(f"the study has no learner {name!r}")

    def parts(self) -> list[Part]:
        """One part per environment, dataset and learner group."""
        groups = list(dict.fromkeys(lp.group for lp in self.learners))
        parts = [Part(env, data, group) for env in self.envs for data in env.datasets for group in groups]
        return [part for part in parts if part.learners(self)]


def part_name(env_id: str, dataset: str) -> str:
    """``cartpole/dqn-s1`` for CartPole-v0's dataset ``cartpole/dqn-s1`` (or ``dqn-s1``)."""
    short = env_id.split("-")[0].lower()
    tail = dataset.split("/", 1)[1] if dataset.startswith(short + "/") else dataset
    return f"{short}/{tail.replace('/', '-')}"


@dataclass(frozen=True)
class Part:
    """One environment, dataset and learner group: the unit the study runs, resumes and reports."""

    env: EnvPlan
    dataset: DatasetPlan
    group: str = ""  # "": every learner

    @property
    def data_name(self) -> str:
        """e.g. ``cartpole/dqn-s1``: where its runs live, whatever the group."""
        return part_name(self.env.env_id, self.dataset.name)

    @property
    def name(self) -> str:
        """e.g. ``cartpole/dqn-s1/quantum``."""
        return f"{self.data_name}/{self.group}" if self.group else self.data_name

    def learners(self, plan: StudyPlan) -> list[LearnerPlan]:
        """The learners of ``plan`` this part runs."""
        own = self.dataset.learners
        return [lp for lp in plan.learners if (not self.group or lp.group == self.group)
                and (own is None or lp.name in own)]


@dataclass(frozen=True)
class RunSpec:
    """One training run: a part, a learner, a configuration and a seed."""

    part: str
    env_id: str
    dataset: str
    bag: str
    learner: str
    kind: str
    config: Config
    seed: int
    steps: int
    base_flags: tuple[str, ...]
    eval_every: int
    eval_episodes: int
    candidate_every: int
    candidates: int

    @property
    def folder(self) -> str:
        """Relative folder of the run under the study's work folder."""
        return f"runs/{self.part}/{self.learner}/{config_label(self.config)}/seed-{self.seed}"


# ---- the plan ---------------------------------------------------------------------------


def _env_steps_and_flags(env_id: str) -> tuple[int, tuple[str, ...]]:
    """Training length and learner flags of the environment's ``config/*.yaml``."""
    from cq2l_ros.qpu_study import config_train_flags

    flags = config_train_flags(env_id)
    steps = 20_000
    if "--steps" in flags:
        i = flags.index("--steps")
        steps = int(flags[i + 1])
        flags = flags[:i] + flags[i + 2:]
    return steps, tuple(flags)


def _dataset_plans(env_id: str) -> tuple[DatasetPlan, ...]:
    """The environment's datasets (``datasets.dataset_specs``); where that module is missing,
    stand-ins ``cq2l collect`` makes: random, and the d3rlpy recipe (DQN, epsilon 0.3; the
    energy heuristic for MountainCar) on three behaviour seeds, 100,000 steps each.
    """
    try:
        from cq2l_ros.datasets import dataset_specs
    except ImportError:
        short = env_id.split("-")[0].lower()
        steps = ("steps", 100_000)
        plans = [DatasetPlan(f"{short}/random", env_id, collect=(("policy", "random"), steps))]
        for seed in (1, 2, 3):
            policy: tuple[tuple[str, Any], ...] = ((("policy", "energy"),) if env_id == "MountainCar-v0"
                                                   else (("policy", "dqn"), ("epsilon", 0.3)))
            name = f"{short}/{policy[0][1]}-s{seed}"
            plans.append(DatasetPlan(name, env_id, collect=(*policy, ("seed", seed), steps)))
        return tuple(plans)
    return tuple(DatasetPlan(spec.name, env_id, spec=spec) for spec in dataset_specs(env_id))


def default_plan(envs: Sequence[str] = ("CartPole-v0", "Acrobot-v1", "MountainCar-v0"),
                 every_learner: bool = False) -> StudyPlan:
    """The study of ``docs/results/``: every dataset of every environment, ``SEEDS``; the headline
    learner on every dataset and the ablation's learners on the ``ABLATION`` datasets (with
    ``every_learner``: every learner on every dataset).
    """
    plans = []
    for env_id in envs:
        steps, flags = _env_steps_and_flags(env_id)
        datasets = _dataset_plans(env_id)
        if not every_learner:
            datasets = tuple(replace(d, learners=ABLATION.get(d.name, (HEADLINE_LEARNER,))) for d in datasets)
        plans.append(EnvPlan(env_id, steps, datasets, flags))
    return StudyPlan(tuple(plans))


#: The smoke run: tiny in every direction.
QUICK = {"env": "CartPole-v0", "learners": ("cq2l", "vqdqn"), "seeds": (0, 1), "steps": 300, "data_steps": 1500,
         "eval_episodes": 3, "eval_points": 3, "candidates": 3, "test_episodes": 5, "configs": 2}


def quick_plan(bag: str | None = None) -> StudyPlan:
    """The ``--quick`` study: one environment, one small dataset (the random one, or ``bag``),
    two learners with two configurations each, two seeds, a few hundred updates, few episodes.
    """
    env_id = QUICK["env"]
    if bag is not None:
        dataset = DatasetPlan("quick", env_id, bag=bag)
    else:
        try:
            from cq2l_ros.datasets import dataset_specs
        except ImportError:  # a random-policy bag of our own
            dataset = DatasetPlan("cartpole/random-quick", env_id,
                                  collect=(("policy", "random"), ("steps", int(QUICK["data_steps"]))))
        else:
            specs = dataset_specs(env_id)
            spec = next((s for s in specs if s.collector == "random"), specs[0])
            spec = replace(spec, steps=QUICK["data_steps"], name=spec.name + "-quick")
            dataset = DatasetPlan(spec.name, env_id, spec=spec)
    learners = tuple(replace(lp, configs=lp.configs[: QUICK["configs"]]) for lp in LEARNERS
                     if lp.name in QUICK["learners"])
    return StudyPlan((EnvPlan(env_id, QUICK["steps"], (dataset,)),), learners, QUICK["seeds"],
                     QUICK["eval_episodes"], QUICK["eval_points"], QUICK["candidates"], QUICK["test_episodes"])


def unavailable_learners(plan: StudyPlan) -> dict[str, str]:
    """Learners of ``plan`` that cannot run here, with the reason."""
    from cq2l_ros.learners import PRESETS

    missing = {}
    for lp in plan.learners:
        if lp.kind == "d3rlpy":
            from cq2l_ros.peers.d3rlpy_cql import unavailable

            reason = unavailable()
            if reason:
                missing[lp.name] = reason
        elif lp.name not in PRESETS:
            missing[lp.name] = f"cq2l train has no learner {lp.name!r} in this version"
    return missing


def part_runs(plan: StudyPlan, part: Part, bag: str, skip: Iterable[str] = ()) -> list[RunSpec]:
    """Every run of ``part`` (learners in ``skip`` left out)."""
    steps = part.env.steps
    eval_every = max(1, steps // plan.eval_points)
    while steps % eval_every:  # the last curve point (and epoch, for d3rlpy) falls on the last update
        eval_every -= 1
    candidate_every = max(eval_every, steps // plan.candidates // eval_every * eval_every)
    skipped = set(skip)
    return [
        RunSpec(part.data_name, part.env.env_id, part.dataset.name, bag, lp.name, lp.kind, config, seed, steps,
                part.env.base_flags, eval_every, plan.eval_episodes, candidate_every, plan.candidates)
        for lp in part.learners(plan) if lp.name not in skipped for config in lp.grid(part.env.base_flags)
        for seed in plan.seeds
    ]
