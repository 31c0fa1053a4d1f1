"""``cq2l reproduce``: the learning study, from datasets to ``docs/results/``.

The study is data (``default_plan``): per environment, its datasets (``datasets.dataset_specs``),
and per learner a tuning grid of the same size for every learner (three configurations: α for
the conservative learners, the encoding / input scaling for the ones without a penalty, the
batch size for behaviour cloning), each configuration trained on ``SEEDS`` training seeds.
CQ2L trains on every dataset, the other learners on the ``ABLATION`` datasets
(``--every-learner``: every learner everywhere).

Phases, in this order, for each part (one environment and dataset):

1. **tune**: every run is ``cq2l train --select fqe`` (the real training path): its candidate
   checkpoints, each scored offline on the protocol's held-out episodes of the data by FQE
   (``selection``) and by the held-out TD error, and on validation episodes (the curve), which
   only the oracle rule reads. A finished run (``run.json``) is skipped: re-running resumes.
2. **choose**: per training seed, each rule picks a (configuration, checkpoint) among all of
   that learner's candidates: ``fqe`` (the headline), ``td`` (cheaper), ``oracle`` (validation
   episodes; reported beside the offline rules, as the oracle it is) and ``default`` (the grid's
   first configuration, final checkpoint: no selection). The choices are written before any
   test episode is played.
3. **test**: every candidate is played on the protocol's test episodes of its training seed
   (``TEST_EPISODES``), the only place the study reads them.

Commands (``python -m cq2l_ros.study ARGS`` is the same as ``cq2l reproduce ARGS``)::

    cq2l reproduce --list                                  # the parts and their run counts
    cq2l reproduce --estimate --jobs 2                     # measured cost per learner, time per part
    cq2l reproduce --part cartpole/dqn-s1/quantum --jobs 2 # one part (resumable), then docs/results/
    cq2l reproduce --part cartpole --jobs 2                # every part of an environment, in turn
    cq2l reproduce --report-only                           # rewrite docs/results/ from finished parts
    cq2l reproduce --quick                                 # the smoke run (under runs/reproduce_quick)

``write_results`` then turns every finished part into ``runs.csv``, ``selections.csv``,
``summary.csv`` (IQM and 95% stratified-bootstrap CIs by ``protocol.interval_estimates``,
fraction of seeds solved, per rule), ``criterion.csv`` and ``correlation.csv`` (Spearman of each
criterion against the test return), figures (matplotlib, optional) and a README.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cq2l_ros import protocol
from cq2l_ros.fileio import write_atomic

if TYPE_CHECKING:
    from cq2l_ros.app.train import TrainRequest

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


# ---- evaluation -------------------------------------------------------------------------


def evaluate_batched(q_values: Callable, env_id: str, split: str, run_seed: int, episodes: int) -> list[float]:
    """Greedy returns of ``episodes`` episodes of ``split`` for ``run_seed``
    (``protocol.episode_seeds``, as ``evaluation.evaluate_policy``), every live episode's
    action from one batched call of ``q_values`` ``(B, D) -> (B, A)`` (``evaluation.evaluate_policies``).
    """
    import numpy as np

    from cq2l_ros.evaluation import evaluate_policies

    def act(_owners: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return np.argmax(np.asarray(q_values(obs), dtype=float), axis=1)

    return list(evaluate_policies(act, env_id, [run_seed], episodes, split)[0].returns)


def candidate_q_values(path: str, n_actions: int) -> Callable:
    """Q-values of a saved candidate: a checkpoint (``.json``) or a d3rlpy model (``.d3``)."""
    if path.endswith(".d3"):
        from cq2l_ros.peers.d3rlpy_cql import load_q_values

        return load_q_values(path, n_actions)
    from cq2l_ros.checkpoint import Checkpoint
    from cq2l_ros.selection import checkpoint_q_values

    return checkpoint_q_values(Checkpoint.load(path))


# ---- phase 1: tune ----------------------------------------------------------------------


@lru_cache(maxsize=4)
def _split_data(bag: str, env_id: str):
    """``(train, held_out)`` of a bag, by the protocol's held-out episodes."""
    from cq2l_ros.data.minari_io import read_datasets
    from cq2l_ros.envs import env_spec

    spec = env_spec(env_id)
    data = read_datasets([bag], spec.obs_dim, spec.n_actions).transitions
    return protocol.holdout_split(data)


def _read_curve(path: Path) -> dict[int, float]:
    """Validation return by update of a ``curve.csv``."""
    from cq2l_ros.plotting import read_curve

    curve = read_curve(path)
    return {int(step): float(value) for step, value in zip(curve["step"], curve["mean_return"])}


def learner_base_flags(learner: str, base_flags: Sequence[str]) -> list[str]:
    """The environment's ``config/*.yaml`` flags a learner trains with: all but the settings its
    preset fixes (``learners.without_preset_settings``, the rule of a ``cq2l train`` run's defaults).
    """
    from cq2l_ros.learners import settings, without_preset_settings

    name_of = {s.option: s.name for s in settings()}
    pairs = list(zip(base_flags[::2], base_flags[1::2]))
    kept = without_preset_settings(learner, {name_of.get(flag, flag): value for flag, value in pairs})
    return [part for flag, value in pairs if name_of.get(flag, flag) in kept for part in (flag, value)]


def train_flags(run: RunSpec) -> tuple[list[str], dict[str, str]]:
    """``(common, own)``: the ``cq2l train`` flags a run shares with its part (environment,
    length, evaluations, candidates, ``--select fqe``) and its own (learner, seed, configuration,
    which come later and so win over the environment's flags).
    """
    common = ["--env", run.env_id, *learner_base_flags(run.learner, run.base_flags), "--steps", str(run.steps),
              "--eval-every", str(run.eval_every),
              "--eval-episodes", str(run.eval_episodes), "--checkpoint-every", str(run.candidate_every),
              "--candidates", str(run.candidates), "--select", "fqe"]
    return common, {"--learner": run.learner, "--seed": str(run.seed), **dict(run.config)}


def train_request(run: RunSpec, out: Path) -> TrainRequest:
    """The training run of ``run`` (``train_flags``: its part's, then its own), into ``out``."""
    from cq2l_ros.app.train import option_pairs, request_from_options

    common, own = train_flags(run)
    # A run without run.json was interrupted: its folder is the study's to start again.
    return request_from_options([run.bag], [*option_pairs(common), *own.items()], str(out), overwrite=True,
                                quiet=True)


def _train_cq2l(run: RunSpec, out: Path) -> float:
    """Train one run (``app.train``, as ``cq2l train``); its update time (evaluations excluded)."""
    from cq2l_ros.app.inprocess import run_quietly
    from cq2l_ros.app.train import train

    summary = run_quietly("train", train, train_request(run, out)).summary
    return float(summary.get("train_seconds", float("nan")))


def _cq2l_candidates(out: Path) -> list[dict[str, Any]]:
    """The candidates of a finished ``cq2l train --select fqe`` run in ``out``, with their FQE
    scores and validation returns (the curve's point at their update).
    """
    from cq2l_ros.app.train import CANDIDATES_DIR, SELECTION_NAME

    selection = json.loads((out / SELECTION_NAME).read_text())
    curve = _read_curve(out / "curve.csv")
    return [{"updates": int(c["updates"]), "path": str(out / CANDIDATES_DIR / f"checkpoint_{c['updates']}.json"),
             "fqe": float(c["score"]), "validation_return": curve[int(c["updates"])]} for c in selection["candidates"]]


def _train_d3rlpy(run: RunSpec, out: Path) -> tuple[list[dict[str, Any]], float]:
    from cq2l_ros.envs import env_spec
    from cq2l_ros.peers import d3rlpy_cql
    from cq2l_ros.training import CurvePoint, write_curve_csv

    n_actions = env_spec(run.env_id).n_actions
    train, _ = _split_data(run.bag, run.env_id)
    curve: list[CurvePoint] = []
    started = time.perf_counter()
    evaluating = [0.0]

    def on_epoch(updates: int, q_values: Callable) -> None:
        import numpy as np

        t0 = time.perf_counter()
        returns = evaluate_batched(q_values, run.env_id, protocol.VALIDATION, run.seed, run.eval_episodes)
        nan = float("nan")
        curve.append(CurvePoint(updates, float(np.mean(returns)), float(np.std(returns)), nan, nan, nan,
                                time.perf_counter() - started))
        evaluating[0] += time.perf_counter() - t0

    # The candidates of cq2l train: the last multiples of candidate_every before the end, and the end.
    earlier = [s for s in range(run.candidate_every, run.steps, run.candidate_every)][-(run.candidates - 1):]
    alpha = float(dict(run.config).get("alpha", 1.0))
    saved = d3rlpy_cql.train(train, n_actions, run.seed, run.steps, alpha, out, run.eval_every,
                             {*earlier[: run.candidates - 1], run.steps} if run.candidates > 1 else {run.steps},
                             on_epoch)
    write_curve_csv(out / "curve.csv", curve)
    by_step = {p.step: p.mean_return for p in curve}
    update_seconds = time.perf_counter() - started - evaluating[0]  # saving candidates included
    return [{"updates": u, "path": str(path), "validation_return": by_step[u]} for u, path in saved], update_seconds


def tune_run(run: RunSpec, workdir: Path) -> dict[str, Any]:
    """Train one run and score its candidates offline; writes and returns ``run.json``
    (skipped, and read back, when it exists). Reads validation episodes only.
    """
    out = workdir / run.folder
    done = out / "run.json"
    if done.exists():
        return json.loads(done.read_text())
    started = time.perf_counter()
    if run.kind == "cq2l":
        update_seconds = _train_cq2l(run, out)
        candidates = _cq2l_candidates(out)
    else:
        candidates, update_seconds = _train_d3rlpy(run, out)
    return score_run(run, workdir, candidates, time.perf_counter() - started, update_seconds)


def score_run(run: RunSpec, workdir: Path, candidates: list[dict[str, Any]], train_seconds: float,
              update_seconds: float = float("nan")) -> dict[str, Any]:
    """Score a trained run's candidates by the held-out TD error (and FQE where the training
    path did not), write ``run.json`` (with the run's wall time and its update time) and return it.
    """
    from cq2l_ros.envs import env_spec
    from cq2l_ros.selection import FQEConfig, held_out_td, score

    started = time.perf_counter()
    _, held_out = _split_data(run.bag, run.env_id)
    n_actions = env_spec(run.env_id).n_actions
    gamma = 0.99
    for cand in candidates:
        q_values = candidate_q_values(cand["path"], n_actions)
        td = held_out_td(q_values, held_out, gamma)
        cand["td"], cand["conservative_gap"] = -td["td_loss"], td["conservative_gap"]
        if "fqe" not in cand:
            cand["fqe"] = score(q_values, held_out, "fqe", gamma)
        cand.setdefault("fqe_states", FQEConfig().states)  # what this process's FQE scores
    record = {"part": run.part, "env_id": run.env_id, "dataset": run.dataset, "learner": run.learner,
              "config": config_label(run.config), "seed": run.seed, "steps": run.steps, "folder": run.folder,
              "candidates": candidates, "wall_seconds": round(train_seconds + time.perf_counter() - started, 2),
              "update_seconds": round(update_seconds, 2)}
    write_atomic(workdir / run.folder / "run.json", json.dumps(record, indent=2) + "\n")
    return record


def tune_group(runs: Sequence[RunSpec], workdir: Path) -> list[dict[str, Any]]:
    """Train ``runs`` (one part, circuits of one shape) as one vectorised group
    (``sweep.run_group``: each member ends as its ``cq2l train`` run), then score each.
    """
    from cq2l_ros.sweep import Member, run_group

    started = time.perf_counter()
    common, _ = train_flags(runs[0])
    if any(train_flags(run)[0] != common for run in runs):
        raise ValueError("a vectorised group's runs must share their common flags (study._stack_groups)")
    members = [Member(run.folder, train_flags(run)[1]) for run in runs]
    outcomes = run_group(members, [runs[0].bag], common, workdir).get("members", {})
    failed = [f"{name}: {o.get('error')}" for name, o in outcomes.items() if o.get("status") != "ok"]
    if failed or len(outcomes) != len(runs):
        raise RuntimeError(f"vectorised group failed: {failed[0] if failed else 'members missing'}")
    share = (time.perf_counter() - started) / len(runs)
    return [score_run(run, workdir, _cq2l_candidates(workdir / run.folder), share,
                      float(outcomes[run.folder]["summary"].get("train_seconds", float("nan"))))  # its share
            for run in runs]


def refresh_fqe(records: Sequence[dict], workdir: Path, bag: str, env_id: str,
                log: Callable[[str], None] = print, chunk: int = 50) -> list[dict]:
    """Re-score, with today's FQE criterion, every candidate whose recorded FQE score was
    computed another way (``fqe_states`` missing or different), and rewrite those ``run.json``
    files; the training is kept. So a change of the criterion (as from first states to every
    held-out state) reaches finished parts without retraining. Reads held-out data only.
    """
    from cq2l_ros.envs import env_spec
    from cq2l_ros.selection import FQEConfig, fitted_q_evaluations, greedy

    config = FQEConfig()
    stale = [r for r in records if any(c.get("fqe_states") != config.states for c in r["candidates"])]
    if not stale:
        return list(records)
    candidates = [c for r in stale for c in r["candidates"]]
    log(f"  FQE: re-scoring {len(candidates)} candidates of {len(stale)} runs ({config.states} held-out states)")
    _, held_out = _split_data(bag, env_id)
    n_actions = env_spec(env_id).n_actions
    for start in range(0, len(candidates), chunk):
        part = candidates[start:start + chunk]
        policies = [greedy(candidate_q_values(c["path"], n_actions)) for c in part]
        results = fitted_q_evaluations(policies, held_out, [0.99] * len(part), config, n_actions)
        for cand, result in zip(part, results):
            cand["fqe"], cand["fqe_states"] = float(result.criterion(config)), config.states
    for record in stale:
        write_atomic(workdir / record["folder"] / "run.json", json.dumps(record, indent=2) + "\n")
    return list(records)


def _stack_groups(runs: Sequence[RunSpec], jobs: int) -> tuple[list[list[RunSpec]], list[RunSpec]]:
    """``(groups, alone)``: ``sweep.vectorised_groups`` of the ``cq2l train`` runs (one part's)."""
    from cq2l_ros.sweep import Member, vectorised_groups

    alone = [r for r in runs if r.kind != "cq2l"]
    # A group trains with one set of common flags, so only runs with the same ones may share a
    # group: the environment's flags differ by learner (CQ2L/C and VQ-DQN drop its alpha).
    by_common: dict[tuple[str, ...], list[RunSpec]] = defaultdict(list)
    for run in runs:
        if run.kind == "cq2l":
            by_common[tuple(train_flags(run)[0])].append(run)
    groups: list[list[RunSpec]] = []
    for common, stackable in by_common.items():
        by_name = {r.folder: r for r in stackable}
        members = [Member(r.folder, train_flags(r)[1]) for r in stackable]
        found, single = vectorised_groups(members, [stackable[0].bag], list(common), Path("."),
                                          max(1, jobs // len(by_common)))
        groups += [[by_name[m.name] for m in g] for g in found]
        alone += [by_name[m.name] for m in single]
    return groups, alone


def _tune_task(task: tuple[tuple[RunSpec, ...], str]) -> list[dict[str, Any]]:
    runs, workdir = task
    if len(runs) == 1:
        return [tune_run(runs[0], Path(workdir))]
    return tune_group(runs, Path(workdir))


def tune(runs: Sequence[RunSpec], workdir: Path, jobs: int = 1, log: Callable[[str], None] = print,
         vectorise: bool = False) -> list[dict]:
    """Phase 1 for ``runs``, ``jobs`` at a time (in this process with 1); progress on ``log``.
    With ``vectorise``, runs whose circuits share a shape train as vectorised groups.
    """
    records: list[dict] = []
    todo = [r for r in runs if not (workdir / r.folder / "run.json").exists()]
    for r in runs:
        if r not in todo:
            records.append(json.loads((workdir / r.folder / "run.json").read_text()))
    started = time.perf_counter()
    log(f"  tune: {len(runs)} runs, {len(runs) - len(todo)} done before, {len(todo)} to run ({jobs} at a time)")

    def finished(record: dict) -> None:
        records.append(record)
        done = len(records) - (len(runs) - len(todo))
        elapsed = time.perf_counter() - started
        eta = elapsed / done * (len(todo) - done)
        log(f"  [{done}/{len(todo)}] {record['learner']} {record['config']} seed {record['seed']}: "
            f"{record['wall_seconds']:.0f}s; elapsed {elapsed:.0f}s, eta {eta:.0f}s")

    groups, alone = _stack_groups(todo, jobs) if vectorise else ([], list(todo))
    units = [tuple(g) for g in groups] + [(run,) for run in alone]
    if groups:
        log(f"  vectorised: {sum(map(len, groups))} runs in {len(groups)} group(s), {len(alone)} alone")
    if jobs <= 1:
        for unit in units:
            for record in _tune_task((unit, str(workdir))):
                finished(record)
    elif units:
        pool = ProcessPoolExecutor(jobs)
        try:
            futures = [pool.submit(_tune_task, (unit, str(workdir))) for unit in units]
            for future in as_completed(futures):
                for record in future.result():
                    finished(record)
        finally:  # on Ctrl-C the runs not started are dropped, not run to the end before the study stops
            pool.shutdown(wait=True, cancel_futures=True)
    return records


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


# ---- phase 3: test ----------------------------------------------------------------------


def _test_task(task: tuple[str, str, int, int]) -> tuple[str, list[float]]:
    path, env_id, seed, episodes = task
    from cq2l_ros.envs import env_spec

    q_values = candidate_q_values(path, env_spec(env_id).n_actions)
    return path, evaluate_batched(q_values, env_id, protocol.TEST, seed, episodes)


def test_returns(records: Sequence[dict], env_id: str, episodes: int, done_file: Path, jobs: int = 1,
                 log: Callable[[str], None] = print) -> dict[str, float]:
    """Phase 3: the mean test return of every candidate (on its training seed's test
    episodes), cached in ``done_file`` by path, with each file's digest beside it
    (``<done_file>.digests.json``): a candidate whose file changed since it was tested (its run
    trained again) is tested again. Entries written before digests were kept are trusted.
    """
    import numpy as np

    cache: dict[str, float] = json.loads(done_file.read_text()) if done_file.exists() else {}
    digest_file = done_file.with_suffix(".digests.json")
    digests: dict[str, str] = json.loads(digest_file.read_text()) if digest_file.exists() else {}
    current = {c["path"]: _file_digest(c["path"]) for r in records for c in r["candidates"]}
    for path, digest in current.items():
        if path in cache and digests.get(path, digest) != digest:
            del cache[path]
    tasks = [(c["path"], env_id, r["seed"], episodes) for r in records for c in r["candidates"]
             if c["path"] not in cache]
    log(f"  test: {len(tasks)} candidates x {episodes} test episodes")
    results: Iterable[tuple[str, list[float]]]
    if jobs <= 1:
        results = map(_test_task, tasks)
    else:
        pool = ProcessPoolExecutor(jobs)
        results = pool.map(_test_task, tasks, chunksize=4)
    try:
        for i, (path, returns) in enumerate(results, 1):
            cache[path], digests[path] = float(np.mean(returns)), current[path]
            if i % 50 == 0 or i == len(tasks):
                # returns first: stopped between the two writes, a new return sits beside the old
                # digest (tested again next time), never an old return beside the new digest
                write_atomic(done_file, json.dumps(cache, indent=1) + "\n")
                write_atomic(digest_file, json.dumps(digests, indent=1) + "\n")
    finally:
        if jobs > 1:
            pool.shutdown(wait=True, cancel_futures=True)  # on Ctrl-C the candidates not started are dropped
    return cache


def _file_digest(path: str) -> str:
    """SHA-256 of a candidate's file (a d3rlpy model, or a checkpoint JSON)."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ---- a part, end to end -----------------------------------------------------------------


def run_part(plan: StudyPlan, part: Part, workdir: Path, jobs: int = 1, log: Callable[[str], None] = print,
             vectorise: bool = True, datasets: Path | None = None) -> dict:
    """Tune (circuits of one shape as vectorised groups unless ``vectorise`` is false), choose,
    test one part; writes ``parts/<part>/manifest.json`` and returns it. Bags are made under
    ``datasets`` (default ``workdir/datasets``) when missing.
    """
    folder = workdir / "parts" / part.name
    manifest_path = folder / "manifest.json"
    earlier_seconds = json.loads(manifest_path.read_text())["wall_seconds"] if manifest_path.exists() else 0.0
    started = time.perf_counter()
    skip = {k: v for k, v in unavailable_learners(plan).items() if k in {lp.name for lp in part.learners(plan)}}
    for name, reason in skip.items():
        log(f"  skipping learner {name}: {reason}")
    bag = str(part.dataset.path(datasets or workdir / "datasets"))
    runs = part_runs(plan, part, bag, skip)
    records = refresh_fqe(tune(runs, workdir, jobs, log, vectorise), workdir, bag, part.env.env_id, log)
    configs = {lp.name: lp.grid_labels(part.env.base_flags) for lp in plan.learners}
    choices = choose(records, configs)
    write_atomic(folder / "choices.json", json.dumps(choices, indent=1) + "\n")  # before any test episode
    tested = test_returns(records, part.env.env_id, plan.test_episodes, folder / "test_returns.json", jobs, log)
    manifest = {"part": part.name, "env_id": part.env.env_id, "dataset": part.dataset.name, "bag": bag,
                "runs": len(runs), "learners": [lp.name for lp in part.learners(plan) if lp.name not in skip],
                "skipped_learners": skip, "seeds": list(plan.seeds), "steps": part.env.steps,
                "test_episodes": plan.test_episodes, "records": sorted(r["folder"] for r in records),
                # a part run again (more learners, a new rule) adds to the time spent on it
                "wall_seconds": round(time.perf_counter() - started + earlier_seconds, 1),
                "run_wall_seconds": round(sum(r["wall_seconds"] for r in records), 1), "complete": True}
    write_atomic(manifest_path, json.dumps(manifest, indent=1) + "\n")
    log(f"  part {part.name} done: {len(runs)} runs, {len(tested)} candidates tested, "
        f"{manifest['wall_seconds']:.0f}s")
    return manifest


# ---- results ----------------------------------------------------------------------------


def load_part(workdir: Path, part: str) -> tuple[dict, list[dict], list[dict], dict[str, float]]:
    """``(manifest, records, choices, test returns)`` of a finished part."""
    folder = workdir / "parts" / part
    manifest = json.loads((folder / "manifest.json").read_text())
    records = [json.loads((workdir / f / "run.json").read_text()) for f in manifest["records"]]
    choices = json.loads((folder / "choices.json").read_text())
    tested = json.loads((folder / "test_returns.json").read_text())
    return manifest, records, choices, tested


def finished_parts(workdir: Path) -> list[str]:
    """Names of the parts with a manifest, sorted."""
    root = workdir / "parts"
    return sorted(str(p.parent.relative_to(root)) for p in root.glob("**/manifest.json")) if root.exists() else []


def write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` atomically as CSV (``columns``, default the first row's keys; floats to 6
    significant digits, non-finite and ``None`` as empty cells); the path.
    """
    columns = list(columns if columns is not None else (rows[0] if rows else ()))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(row.get(k)) for k in columns})
    return write_atomic(path, buffer.getvalue())


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return "" if value is None else value


RUN_COLUMNS = ("env_id", "dataset", "learner", "config", "seed", "final_updates", "final_test_return",
               *(f"{c}_{k}" for c in ("fqe", "td", "oracle") for k in ("updates", "score", "validation_return",
                                                                         "test_return")))
SELECTION_COLUMNS = ("env_id", "dataset", "learner", "seed", "rule", "config", "updates", "fqe", "td",
                     "validation_return", "test_return")
SUMMARY_COLUMNS = ("env_id", "dataset", "learner", "rule", "seeds", "iqm", "ci_low", "ci_high", "mean",
                   "solved_fraction", "goal_seed_fraction", "goal_met", "hindsight_iqm", "regret", "paper")
CRITERION_COLUMNS = ("env_id", "dataset", "learner", "config", "seed", "updates", "fqe", "td", "conservative_gap",
                     "validation_return", "test_return")
CORRELATION_COLUMNS = ("env_id", "dataset", "learner", "criterion", "candidates", "spearman")


def collect_rows(workdir: Path, parts: Sequence[str], reps: int = BOOTSTRAP_REPS) -> dict[str, list[dict]]:
    """Every CSV's rows from the finished ``parts``."""
    from cq2l_ros.selection import spearman

    runs, selections, criterion, correlation = [], [], [], []
    for part in parts:
        manifest, records, choices, tested = load_part(workdir, part)
        key = {"env_id": manifest["env_id"], "dataset": manifest["dataset"]}
        for record in records:
            cands = record["candidates"]
            final = max(cands, key=lambda c: c["updates"])
            row = {**key, "learner": record["learner"], "config": record["config"], "seed": record["seed"],
                   "final_updates": final["updates"], "final_test_return": tested.get(final["path"])}
            for crit, field_name in (("fqe", "fqe"), ("td", "td"), ("oracle", "validation_return")):
                best = max(cands, key=lambda c: (_finite(c[field_name]), c["updates"]))
                row.update({f"{crit}_updates": best["updates"], f"{crit}_score": best[field_name],
                            f"{crit}_validation_return": best["validation_return"],
                            f"{crit}_test_return": tested.get(best["path"])})
            runs.append(row)
            for c in cands:
                criterion.append({**key, "learner": record["learner"], "config": record["config"],
                                  "seed": record["seed"], **{k: c.get(k) for k in CRITERION_COLUMNS if k in c},
                                  "test_return": tested.get(c["path"])})
        for choice in choices:
            selections.append({**key, **choice, "test_return": tested.get(choice["path"])})
    for env_id, dataset in sorted({(r["env_id"], r["dataset"]) for r in criterion}):
        key = {"env_id": env_id, "dataset": dataset}
        part_rows = [r for r in criterion if r["env_id"] == env_id and r["dataset"] == dataset]
        for learner in [None, *sorted({r["learner"] for r in part_rows})]:
            rows = [r for r in part_rows if learner is None or r["learner"] == learner]
            for crit in ("fqe", "td", "validation_return"):
                pairs = [(r[crit], r["test_return"]) for r in rows
                         if r.get(crit) is not None and math.isfinite(r[crit]) and r["test_return"] is not None]
                rho = spearman([p[0] for p in pairs], [p[1] for p in pairs]) if len(pairs) >= 2 else float("nan")
                correlation.append({**key, "learner": learner or "all", "criterion": crit,
                                    "candidates": len(pairs), "spearman": rho})
    return {"runs": runs, "selections": selections, "criterion": criterion, "correlation": correlation,
            "summary": summarise(selections, criterion, reps)}


def summarise(selections: Sequence[dict], criterion: Sequence[dict], reps: int = BOOTSTRAP_REPS) -> list[dict]:
    """Per environment, dataset, learner and rule: IQM of the seeds' test returns with its 95%
    stratified-bootstrap CI, mean, fraction of seeds solved, the study's goal (``protocol.GOALS``:
    share of seeds at its per-seed part, met or not); beside it the IQM of the best
    candidate of each seed in hindsight (by test return) and the regret of the rule.
    """
    import numpy as np
    from rliable import metrics

    from cq2l_ros.protocol import fraction_solved, goal_check, interval_estimates

    hindsight: dict[tuple, dict[int, float]] = defaultdict(dict)
    for r in criterion:
        k = (r["env_id"], r["dataset"], r["learner"])
        if r["test_return"] is not None:
            hindsight[k][r["seed"]] = max(hindsight[k].get(r["seed"], -math.inf), r["test_return"])
    groups: dict[tuple, list[float]] = defaultdict(list)
    for s in selections:
        if s["test_return"] is not None:
            groups[(s["env_id"], s["dataset"], s["learner"], s["rule"])].append(s["test_return"])
    rows = []
    for (env_id, dataset, learner, rule), values in sorted(groups.items(), key=lambda kv: (
            kv[0][0], kv[0][1], kv[0][2], RULES.index(kv[0][3]))):
        scores = np.asarray(values, dtype=float)
        est = interval_estimates(scores, reps=reps)
        best = np.asarray(list(hindsight[(env_id, dataset, learner)].values()), dtype=float)
        best_iqm = float(metrics.aggregate_iqm(best[:, None])) if best.size else float("nan")
        at_goal, met = goal_check(scores, est["iqm"], env_id)
        rows.append({"env_id": env_id, "dataset": dataset, "learner": learner, "rule": rule, "seeds": len(values),
                     **est, "mean": float(scores.mean()), "solved_fraction": fraction_solved(scores, env_id),
                     "goal_seed_fraction": at_goal, "goal_met": met,
                     "hindsight_iqm": best_iqm, "regret": best_iqm - est["iqm"],
                     "paper": PAPER.get((env_id, learner)) if rule == HEADLINE_RULE else None})
    return rows


def write_results(workdir: Path, out: Path, parts: Sequence[str] | None = None, figures: bool = True,
                  log: Callable[[str], None] = print, reps: int = BOOTSTRAP_REPS) -> dict[str, Any]:
    """Write every CSV, the figures and the README under ``out`` from the finished parts
    (``reps`` bootstrap resamples per CI).
    """
    parts = list(parts) if parts is not None else finished_parts(workdir)
    rows = collect_rows(workdir, parts, reps)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "runs.csv", rows["runs"], RUN_COLUMNS)
    write_csv(out / "selections.csv", rows["selections"], SELECTION_COLUMNS)
    write_csv(out / "summary.csv", rows["summary"], SUMMARY_COLUMNS)
    write_csv(out / "criterion.csv", rows["criterion"], CRITERION_COLUMNS)
    write_csv(out / "correlation.csv", rows["correlation"], CORRELATION_COLUMNS)
    manifests = [load_part(workdir, p)[0] for p in parts]
    write_atomic(out / "parts.json", json.dumps(manifests, indent=1) + "\n")
    from cq2l_ros.plotting import PlotError

    made: list[str] = []
    why_none = "not asked for (--no-figures)"
    if figures:
        try:
            made = plot_results(workdir, out, rows)
        except PlotError as err:
            log(f"  figures skipped: {err}")
            why_none = str(err)
    write_atomic(out / "README.md", results_readme(rows, manifests, made, why_none))
    return {"parts": parts, "figures": made, "out": str(out)}


# ---- figures ----------------------------------------------------------------------------


def _slug(text: str) -> str:
    return text.replace("/", "-").replace(" ", "_")


#: Figure width (inches at dpi 100: pixels / 100), to read at the README's width.
FIGURE_WIDTH = 8.5
FIGURE_DPI = 100
#: The rules the IQM figure shows, with their markers and opacity (the headline solid).
_IQM_RULES = ((HEADLINE_RULE, "o", 1.0), ("td", "s", 0.45), ("oracle", "^", 0.45))
_DATASET_MARKERS = "osD^vP*X"


def _learner_rank(name: str) -> int:
    """Position of a learner in ``LEARNERS`` (unknown ones last): the order of every figure and table."""
    names = [lp.name for lp in LEARNERS]
    return names.index(name) if name in names else len(names)


def _value(row: dict, key: str) -> float:
    """A number of a row (CSV text or float); NaN when empty."""
    value = row.get(key)
    return float("nan") if value in (None, "") else float(value)


def _environments(pairs: Iterable[tuple[str, str]]) -> dict[str, list[str]]:
    """``{env_id: its datasets}`` of ``(env_id, dataset)`` pairs: the goals' environments first
    (``protocol.GOALS`` order), datasets sorted.
    """
    by_env: dict[str, set[str]] = defaultdict(set)
    for env_id, dataset in pairs:
        by_env[env_id].add(dataset)
    order = [*protocol.GOALS, *sorted(set(by_env) - set(protocol.GOALS))]
    return {env_id: sorted(by_env[env_id]) for env_id in order if env_id in by_env}


def _short(dataset: str) -> str:
    """``cartpole/dqn-s1`` -> ``dqn-s1``: the environment is in the panel already."""
    return dataset.split("/", 1)[-1]


def _dataset_styles(summary: Sequence[dict]) -> dict[tuple[str, str], tuple[Any, str]]:
    """``(colour, marker)`` per ``(env_id, dataset)``: distinct within an environment, the same
    in every figure (from the summary's datasets, so a figure of a subset keeps them).
    """
    from cq2l_ros.plotting import pyplot

    cmap = pyplot().get_cmap("tab10")
    envs = _environments((r["env_id"], r["dataset"]) for r in summary)
    return {(env_id, d): (cmap(i % 10), _DATASET_MARKERS[i % len(_DATASET_MARKERS)])
            for env_id, datasets in envs.items() for i, d in enumerate(datasets)}


def _learner_colours() -> dict[str, Any]:
    """One colour per learner of ``LEARNERS`` (curves and scatter), whichever learners a part ran."""
    from cq2l_ros.plotting import pyplot

    cmap = pyplot().get_cmap("tab10")
    return {lp.name: cmap(i % 10) for i, lp in enumerate(LEARNERS)}


def _goal_label(env_id: str) -> str:
    return f"goal: IQM ≥ {protocol.GOALS[env_id][0]:g}"


def iqm_figure(summary: Sequence[dict]) -> Any:
    """Test-return IQM with 95% CIs (``HEADLINE_RULE`` solid, td and oracle faded): one column per
    environment, in it one panel per dataset listing only the learners that ran there (the
    study's order, top to bottom), a shared x range and the environment's goal as a dashed line.
    Each panel's gid is its dataset. The figure (the caller saves and closes it).
    """
    from cq2l_ros.plotting import pyplot

    plt = pyplot()
    rules = {rule for rule, _, _ in _IQM_RULES}
    drawn = {(r["env_id"], r["dataset"], r["learner"], r["rule"]): r for r in summary if r["rule"] in rules}
    envs = _environments((e, d) for e, d, _, _ in drawn)
    learners = {(e, d): sorted({lrn for e2, d2, lrn, _ in drawn if (e2, d2) == (e, d)}, key=_learner_rank)
                for e, ds in envs.items() for d in ds}
    styles = _dataset_styles(summary)
    row_in, title_in, axis_in = 0.19, 0.32, 0.45  # a learner's row, a panel's title, the x axis
    heights = {e: [len(learners[(e, d)]) * row_in for d in ds] for e, ds in envs.items()}
    column_in = {e: sum(h) + title_in * len(h) + axis_in for e, h in heights.items()}
    tallest = max(column_in.values(), default=1.0)
    fig = plt.figure(figsize=(FIGURE_WIDTH, tallest + 0.75), layout="constrained")
    columns = fig.subfigures(1, max(len(envs), 1), squeeze=False)[0]
    for column, (env_id, datasets) in zip(columns, envs.items()):
        spare = tallest - column_in[env_id]  # an empty cell keeps every learner's row the same height
        ratios = heights[env_id] + ([spare] if spare > row_in else [])
        axes = column.subplots(len(ratios), 1, height_ratios=ratios, squeeze=False)[:, 0]
        values = [v for (e, _, _, _), r in drawn.items() if e == env_id for v in (_value(r, "ci_low"),
                                                                                  _value(r, "ci_high"))]
        goal = protocol.GOALS.get(env_id, (None,))[0]
        values = [v for v in [*values, goal] if v is not None and math.isfinite(v)]
        pad = 0.05 * (max(values) - min(values) or 1.0)
        for k, (ax, dataset) in enumerate(zip(axes, datasets)):
            names = learners[(env_id, dataset)]
            colour, _ = styles[(env_id, dataset)]
            for rule, marker, alpha in _IQM_RULES:
                for i, learner in enumerate(names):
                    row = drawn.get((env_id, dataset, learner, rule))
                    if row is None:
                        continue
                    iqm, low, high = (_value(row, c) for c in ("iqm", "ci_low", "ci_high"))
                    offset = {HEADLINE_RULE: 0.0, "td": 0.25, "oracle": -0.25}[rule]
                    ax.errorbar(iqm, len(names) - 1 - i + offset, xerr=[[iqm - low], [high - iqm]], fmt=marker,
                                color=colour, alpha=alpha, markersize=4, elinewidth=1.2, capsize=0)
            if goal is not None:
                ax.axvline(goal, color="black", linestyle="--", linewidth=1)
            ax.set_yticks(range(len(names)), names[::-1], fontsize=7)
            ax.set_ylim(-0.6, len(names) - 0.4)
            ax.set_xlim(min(values) - pad, max(values) + pad)
            ax.set_title(_short(dataset), fontsize=8, loc="left", pad=2)
            ax.set_gid(dataset)
            ax.grid(axis="x", alpha=0.3)
            ax.tick_params(axis="x", labelsize=7, labelbottom=k == len(datasets) - 1)
            ax.locator_params(axis="x", nbins=5)  # a third of the width: few ticks stay legible
        axes[len(datasets) - 1].set_xlabel("test return", fontsize=8)
        for ax in axes[len(datasets):]:
            ax.set_visible(False)
        column.suptitle(env_id + (f"\n{_goal_label(env_id)}" if goal is not None else ""), fontsize=9)
    handles = [plt.Line2D([], [], color="dimgrey", marker=m, alpha=a, linestyle="none", label=f"{r} rule")
               for r, m, a in _IQM_RULES]
    handles.append(plt.Line2D([], [], color="black", linestyle="--", linewidth=1, label="goal"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)
    fig.suptitle("Test return IQM with 95% CI, per dataset", fontsize=10)
    return fig


def ablation_figure(summary: Sequence[dict]) -> Any | None:
    """The ``HEADLINE_RULE``-selected IQM with its 95% CI of every learner (x, the study's order),
    one panel per environment with its own y axis, one colour and marker per dataset (as in
    ``iqm_figure``); the goal and the paper's numbers as reference marks. Only datasets where at
    least two learners ran; None when there are none.
    """
    from cq2l_ros.plotting import pyplot

    head = {(r["env_id"], r["dataset"], r["learner"]): r for r in summary if r["rule"] == HEADLINE_RULE}
    ran: dict[tuple[str, str], list[str]] = defaultdict(list)
    for env_id, dataset, learner in head:
        ran[(env_id, dataset)].append(learner)
    envs = _environments(pair for pair, names in ran.items() if len(names) >= 2)
    if not envs:
        return None
    plt = pyplot()
    styles = _dataset_styles(summary)
    fig, axes = plt.subplots(len(envs), 1, figsize=(FIGURE_WIDTH, 0.4 + 3.0 * len(envs)), layout="constrained",
                             squeeze=False)
    for ax, (env_id, datasets) in zip(axes[:, 0], envs.items()):
        names = sorted({lrn for d in datasets for lrn in ran[(env_id, d)]}, key=_learner_rank)
        spread = min(0.6, 0.12 * (len(datasets) - 1))
        for j, dataset in enumerate(datasets):
            colour, marker = styles[(env_id, dataset)]
            offset = -spread / 2 + spread * j / max(len(datasets) - 1, 1)
            points = [(i + offset, head[(env_id, dataset, lrn)]) for i, lrn in enumerate(names)
                      if (env_id, dataset, lrn) in head]
            iqm, low, high = ([_value(r, c) for _, r in points] for c in ("iqm", "ci_low", "ci_high"))
            ax.errorbar([x for x, _ in points], iqm, yerr=[[m - lo for m, lo in zip(iqm, low)],
                                                           [h - m for m, h in zip(iqm, high)]],
                        fmt=marker, color=colour, markersize=5, capsize=2, linestyle="none", label=_short(dataset))
        paper = {lrn: _value(r, "paper") for (e, _, lrn), r in head.items() if e == env_id}
        marks = [(i, paper[lrn]) for i, lrn in enumerate(names) if math.isfinite(paper.get(lrn, math.nan))]
        if marks:
            ax.plot(*zip(*marks), linestyle="none", marker="_", markersize=26, markeredgewidth=2.5, color="black",
                    label="paper (Cheng et al. 2023)")
        if env_id in protocol.GOALS:
            ax.axhline(protocol.GOALS[env_id][0], color="black", linestyle="--", linewidth=1, label=_goal_label(env_id))
        ax.set_xticks(range(len(names)), names, fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_ylabel("test return", fontsize=8)
        ax.set_title(f"{env_id}: test return IQM, 95% CI ({HEADLINE_RULE}-selected)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="y", labelsize=7)
        handles, labels = ax.get_legend_handles_labels()
        order = sorted(range(len(labels)), key=lambda k: labels[k].startswith(("paper", "goal")))  # datasets first
        ax.legend([handles[k] for k in order], [labels[k] for k in order], loc="upper left",
                  bbox_to_anchor=(1.01, 1.0), fontsize=7, title="dataset", title_fontsize=7)
    return fig


def criterion_figure(criterion: Sequence[dict], correlation: Sequence[dict]) -> Any:
    """Each candidate's offline criterion (rows: FQE, minus TD error) against its test return, one
    column per environment (its own axes), a colour per learner; each panel's title gives the
    spread of the per-dataset Spearman correlations (``correlation.csv`` has each one).
    """
    from statistics import median

    from cq2l_ros.plotting import plot_scatter, pyplot

    plt = pyplot()
    envs = list(_environments((r["env_id"], r["dataset"]) for r in criterion))
    colours = _learner_colours()
    crits = (("fqe", "FQE value (held-out episodes)"), ("td", "minus held-out TD error"))
    fig, axes = plt.subplots(len(crits), max(len(envs), 1), figsize=(FIGURE_WIDTH, 5.6), layout="constrained",
                             squeeze=False)
    seen: dict[str, Any] = {}
    for col, env_id in enumerate(envs):
        rows = [r for r in criterion if r["env_id"] == env_id and r["test_return"] is not None]
        for (crit, xlabel), ax in zip(crits, axes[:, col]):
            for learner in sorted({r["learner"] for r in rows}, key=_learner_rank):
                pts = [(r[crit], r["test_return"]) for r in rows if r["learner"] == learner
                       and r.get(crit) is not None and math.isfinite(r[crit])]
                if pts:
                    points = plot_scatter(ax, *zip(*pts), label=learner, xlabel=xlabel)
                    points.set_color(colours.get(learner, "grey"))
                    points.set_sizes([8])
                    points.set_alpha(0.5)
                    seen.setdefault(learner, points)
            rho = [_value(r, "spearman") for r in correlation if r["env_id"] == env_id and r["learner"] == "all"
                   and r["criterion"] == crit]
            rho = [v for v in rho if math.isfinite(v)]
            spread = (f"Spearman ρ per dataset: median {median(rho):.2f} ({min(rho):.2f}…{max(rho):.2f})"
                      if rho else "Spearman ρ: –")
            ax.set_title(f"{env_id}\n{spread}", fontsize=7.5)
            ax.xaxis.label.set_fontsize(8)
            ax.set_ylabel("test return" if col == 0 else "", fontsize=8)
            ax.tick_params(labelsize=7)
    names = sorted(seen, key=_learner_rank)
    fig.legend([seen[n] for n in names], names, loc="outside lower center", ncols=min(len(names), 8), fontsize=8,
               markerscale=2, frameon=False)
    return fig


def _save(fig: Any, path: Path) -> str:
    """Write ``fig`` to ``path`` and close it; the file's name."""
    from cq2l_ros.plotting import pyplot

    try:
        fig.savefig(path, dpi=FIGURE_DPI)
    finally:
        pyplot().close(fig)
    return path.name


def plot_results(workdir: Path, out: Path, rows: dict[str, list[dict]]) -> list[str]:
    """Learning curves, IQM with CIs (``iqm_figure``), the ablation (``ablation_figure``, when
    some dataset compares learners) and criterion-vs-test scatters (``criterion_figure``), as
    PNGs; the file names (relative to ``out``).
    """
    from cq2l_ros.plotting import plot_curves, pyplot, read_curve

    plt = pyplot()
    made = []
    summary = rows["summary"]
    colours = _learner_colours()
    # Learning curves of the runs the headline rule chose (validation episodes), per dataset.
    chosen = {(s["env_id"], s["dataset"], s["learner"], s["seed"]): s["config"] for s in rows["selections"]
              if s["rule"] == HEADLINE_RULE}
    runs = {(r["env_id"], r["dataset"], r["learner"], r["config"], r["seed"]): r for r in rows["runs"]}
    for env_id, datasets in _environments((r["env_id"], r["dataset"]) for r in summary).items():
        for dataset in datasets:
            curves: dict[str, list] = defaultdict(list)
            for (e, d, learner, seed), config in chosen.items():
                run = runs.get((e, d, learner, config, seed))
                if (e, d) != (env_id, dataset) or run is None:
                    continue
                path = (workdir / "runs" / part_name(env_id, dataset) / learner / run["config"] / f"seed-{seed}"
                        / "curve.csv")
                if path.exists():
                    curves[learner].append(read_curve(path))
            if not curves:
                continue
            fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 4), layout="constrained")
            for learner in sorted(curves, key=_learner_rank):  # fainter bands when many overlap
                plot_curves(ax, curves[learner], label=learner, color=colours.get(learner),
                            alpha=0.2 if len(curves) <= 3 else 0.1)
            if env_id in protocol.GOALS:
                ax.axhline(protocol.GOALS[env_id][0], color="black", linestyle="--", linewidth=1,
                           label=_goal_label(env_id) + " (test)")
            ax.set(xlabel="updates", ylabel="validation return",
                   title=f"{env_id} — {_short(dataset)}: {HEADLINE_RULE}-chosen runs, mean and 95% CI over seeds")
            ax.title.set_fontsize(9)
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
            made.append(_save(fig, out / f"curves_{_slug(part_name(env_id, dataset))}.png"))
    if summary:
        made.append(_save(iqm_figure(summary), out / "iqm.png"))
    ablation = ablation_figure(summary)
    if ablation is not None:
        made.append(_save(ablation, out / "ablation.png"))
    if rows["criterion"]:
        made.append(_save(criterion_figure(rows["criterion"], rows["correlation"]), out / "criterion_scatter.png"))
    return made


# ---- the README ------------------------------------------------------------------------


def _num(value: Any, digits: int = 1) -> str:
    if value is None or value == "" or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{float(value):.{digits}f}"


def _yes_no(value: Any) -> str:
    return "" if value in (None, "") else ("yes" if value in (True, "True", "true", 1) else "no")


def results_readme(rows: dict[str, list[dict]], manifests: Sequence[dict], figures: Sequence[str],
                   why_no_figures: str = "") -> str:
    """``docs/results/README.md``: every table from the CSVs beside it, every figure named (or,
    with none, ``why_no_figures``).
    """
    lines = ["# Learning results", "",
             "Generated by `cq2l reproduce` from the CSV files in this folder; do not edit by hand. "
             "Every number below is a row of `summary.csv` (per environment, dataset, learner and selection "
             "rule) or `correlation.csv`; the runs behind them are in `runs.csv`, `selections.csv` and "
             "`criterion.csv`.", "",
             f"Protocol: test returns are the mean over {manifests[0]['test_episodes'] if manifests else '?'} test "
             "episodes per training seed (`protocol.TEST`), played only after every choice was made; IQM and 95% "
             "stratified-bootstrap CIs over training seeds (rliable). Rules: **fqe_final** (headline: the "
             "configuration chosen by fitted Q evaluation on held-out episodes of the data among every "
             "configuration's final checkpoint), **fqe** (configuration and checkpoint both chosen by FQE), **td** (held-out TD "
             "error), **oracle** (validation episodes: not available offline, shown as a bound), **default** (the "
             "first configuration's final checkpoint). *hindsight*: IQM of each seed's best candidate by test "
             "return.", ""]
    lines += ["| part | runs | learners | seeds | updates | wall s | skipped |", "|---|---|---|---|---|---|---|"]
    for m in manifests:
        skipped = "; ".join(f"{k}: {v}" for k, v in m["skipped_learners"].items()) or ""
        lines.append(f"| {m['part']} | {m['runs']} | {len(m['learners'])} | {len(m['seeds'])} | {m['steps']} | "
                     f"{m['wall_seconds']:.0f} | {skipped} |")
    lines.append("")
    summary = rows["summary"]
    for env_id, dataset in sorted({(r["env_id"], r["dataset"]) for r in summary}):
        lines += [f"## {env_id} — {dataset}", "",
                  "| learner | fqe_final IQM [95% CI] | solved | seeds at goal | goal met | fqe IQM | td IQM | oracle IQM | "
                  "default IQM "
                  "[95% CI] | default seeds at goal | hindsight | paper |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        by = {(r["learner"], r["rule"]): r for r in summary if (r["env_id"], r["dataset"]) == (env_id, dataset)}
        for learner in sorted({k[0] for k in by}, key=_learner_rank):
            head = by.get((learner, HEADLINE_RULE), {})
            default = by.get((learner, "default"), {})
            cells = [f"{_num(head.get('iqm'))} [{_num(head.get('ci_low'))}, {_num(head.get('ci_high'))}]",
                     _num(head.get("solved_fraction"), 2), _num(head.get("goal_seed_fraction"), 2),
                     _yes_no(head.get("goal_met"))]
            cells += [_num(by.get((learner, rule), {}).get("iqm")) for rule in ("fqe", "td", "oracle")]
            cells += [f"{_num(default.get('iqm'))} [{_num(default.get('ci_low'))}, {_num(default.get('ci_high'))}]",
                      _num(default.get("goal_seed_fraction"), 2)]
            cells += [_num(head.get("hindsight_iqm")), _num(head.get("paper"))]
            lines.append(f"| {learner} | " + " | ".join(cells) + " |")
        corr = [r for r in rows["correlation"] if (r["env_id"], r["dataset"]) == (env_id, dataset)
                and r["learner"] == "all"]
        if corr:
            lines += ["", "Spearman rank correlation with the test return over every candidate (all learners): "
                      + ", ".join(f"{r['criterion']} {_num(r['spearman'], 2)} (n={r['candidates']})" for r in corr)]
        curve = f"curves_{_slug(part_name(env_id, dataset))}.png"
        if curve in figures:
            lines += ["", f"![learning curves, {env_id} {dataset}]({curve})"]
        lines.append("")
    for name, caption in (("iqm.png", f"test return IQM with 95% CIs per dataset, a column per environment "
                                      f"(summary.csv; rules {HEADLINE_RULE}/td/oracle; dashed: the goal)"),
                          ("ablation.png", f"ablation: {HEADLINE_RULE}-selected IQM with 95% CI per learner, a panel "
                                           "per environment, datasets where two or more learners ran (summary.csv; "
                                           "bars: the paper's numbers; dashed: the goal)"),
                          ("criterion_scatter.png", "offline criterion vs test return per candidate, a column per "
                                                    "environment (criterion.csv, correlation.csv)")):
        if name in figures:
            lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    if not figures:
        lines += [f"(No figures: {why_no_figures or 'none were drawn'}.)", ""]
    lines += ["The paper (Cheng et al., AAAI 2023) reports CartPole-v0 CQ2L ≈ 184 and offline VQ-DQN ≈ 40 "
              "(mean of 10 episodes, 5 seeds, its own dataset); they are in the `paper` column beside ours.", ""]
    return "\n".join(lines)


# ---- estimate ---------------------------------------------------------------------------


def estimate(plan: StudyPlan, workdir: Path, jobs: int, probe_steps: tuple[int, int] = (50, 1000),
             log: Callable[[str], None] = print) -> list[dict]:
    """Measure, per environment and learner, on a small random-policy bag: the cost of an
    update (a short real run after a warm-up run, its update time alone), of a greedy step one episode at a time (the
    validation curve) and batched (the test phase), and of FQE on a held-out set of the size a
    100,000-step dataset holds out. Extrapolate each part at ``jobs`` runs at a time, with every
    episode at the task's step limit (an upper bound). One row per part.
    """
    import tempfile

    import numpy as np

    from cq2l_ros.envs import env_spec
    from cq2l_ros.selection import score

    skip = unavailable_learners(plan)
    learners = [lp for lp in plan.learners if lp.name not in skip]
    per_env: dict[str, dict[str, dict[str, float]]] = {}
    for env in plan.envs:
        spec = env_spec(env.env_id)
        probe = DatasetPlan(f"probe-{env.env_id}", env.env_id, collect=(("policy", "random"), ("steps", 5000)))
        bag = str(probe.path(workdir / "datasets"))
        train, held_out = _split_data(bag, env.env_id)
        reps = max(1, round(0.1 * 100_000 / len(held_out)))
        big_held_out = type(held_out).concatenate([held_out] * reps)
        costs: dict[str, dict[str, float]] = {}
        for lp in learners:
            seconds = []
            with tempfile.TemporaryDirectory() as tmp:
                for steps in probe_steps:
                    probe_plan = replace(plan, seeds=(0,), eval_points=1, candidates=1, eval_episodes=1)
                    run = next(r for r in part_runs(probe_plan, Part(replace(env, steps=steps), probe), bag)
                               if r.learner == lp.name and r.config == lp.grid(env.base_flags)[0])
                    t0 = time.perf_counter()
                    record = tune_run(run, Path(tmp) / str(steps))
                    seconds.append(time.perf_counter() - t0)
                q_values = candidate_q_values(record["candidates"][-1]["path"], spec.n_actions)
                t0 = time.perf_counter()
                score(q_values, big_held_out, "fqe", 0.99)
                fqe_s = time.perf_counter() - t0
                obs = train.obs[:64]
                q_values(obs[:1])  # warm-up: first calls load kernels
                t0 = time.perf_counter()
                for row in obs:
                    q_values(row[None, :])
                single = time.perf_counter() - t0
                t0 = time.perf_counter()
                q_values(np.repeat(obs, 2, axis=0)[:100])
                batched = time.perf_counter() - t0
            update_s = record["update_seconds"] / probe_steps[-1]
            costs[lp.name] = {"update_s": update_s, "fqe_s": fqe_s, "step_s": single / len(obs) + 2e-5,
                              "batch_step_s": batched / 100 + 2e-5}  # + a gymnasium step
            log(f"  {env.env_id} {lp.name}: {update_s * 1e3:.2f} ms/update, FQE {fqe_s:.1f}s on "
                f"{len(big_held_out)} held-out transitions, greedy step {costs[lp.name]['step_s'] * 1e6:.0f} us "
                f"(batched {costs[lp.name]['batch_step_s'] * 1e6:.0f} us)")
        per_env[env.env_id] = costs
    rows = []
    for part in plan.parts():
        horizon = env_spec(part.env.env_id).max_episode_steps
        run_s = test_s = 0.0
        runs = 0
        for lp in [lp for lp in part.learners(plan) if lp.name not in skip]:
            c = per_env[part.env.env_id][lp.name]
            n = len(lp.configs) * len(plan.seeds)
            runs += n
            one = (part.env.steps * c["update_s"] + plan.candidates * c["fqe_s"]
                   + (plan.eval_points + 1) * plan.eval_episodes * horizon * c["step_s"])
            run_s += n * one
            test_s += n * plan.candidates * plan.test_episodes * horizon * c["batch_step_s"]
        wall = (run_s + test_s) / max(1, min(jobs, 2))
        rows.append({"part": part.name, "runs": runs, "run_cpu_s": round(run_s), "test_cpu_s": round(test_s),
                     "wall_s": round(wall), "jobs": jobs})
    return rows


# ---- the command ------------------------------------------------------------------------


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``cq2l reproduce`` to the ``cq2l`` subparsers ``sub``."""
    p = sub.add_parser(
        "reproduce", help="run the learning study (or a part of it) and write docs/results/",
        description="The study of docs/results/: CQ2L on every dataset and the ablation's learners on each "
        "environment's clean behaviour-seed and expert sets, every learner with the same tuning budget, "
        "checkpoints and configurations chosen offline (FQE headline, held-out TD, validation-episode oracle "
        "beside), test episodes played only after every choice. Runs in parts (one environment and dataset "
        "each), resumable: a finished run or part is not run again.")
    p.add_argument("--part", action="append", default=[], metavar="NAME",
                   help="run only this part (e.g. cartpole/dqn-s1/quantum) or every part under a prefix "
                   "(cartpole/dqn-s1, cartpole); repeatable (default: every part, one after another)")
    p.add_argument("--learners", metavar="A,B", help="run only these learners of each part (comma-separated, e.g. "
                   "cq2l); a later run without it adds the others to the same part")
    p.add_argument("--every-learner", action="store_true", help="every learner on every dataset (default: CQ2L on "
                   "every dataset, the whole ablation on each environment's dqn-s3 (energy-s3) and expert sets)")
    p.add_argument("--list", action="store_true", help="list the parts and their run counts, then exit")
    p.add_argument("--estimate", action="store_true", help="measure a short run of each learner and print the "
                   "estimated wall time of each part, then exit")
    p.add_argument("--quick", action="store_true", help="smoke run: one small CartPole dataset, two learners, two "
                   "configurations, two seeds, 300 updates, few episodes (writes under runs/reproduce_quick)")
    p.add_argument("--bag", help="with --quick: use this bag instead of collecting one")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time, one process and one BLAS thread each "
                   "(default 1; use the number of cores)")
    p.add_argument("--workdir", help="datasets, runs and part manifests (default runs/reproduce; --quick: "
                   "runs/reproduce_quick)")
    p.add_argument("--out", help="CSV, figures and README (default docs/results; --quick: WORKDIR/results)")
    p.add_argument("--datasets", help="root of the dataset bags (python -m cq2l_ros.datasets --root); missing ones "
                   "are collected there (default WORKDIR/datasets)")
    p.add_argument("--no-figures", action="store_true", help="write the CSVs and README only")
    p.add_argument("--no-vectorise", action="store_true", help="train every run alone (default: circuits of one "
                   "shape train as vectorised groups, as cq2l sweep --vectorise)")
    p.add_argument("--report-only", action="store_true", help="only rewrite the results from the finished parts")
    p.add_argument("--replace-results", action="store_true", help="write OUT even when it reports parts that the "
                   "new results would not (default: refused, so results are never replaced by fewer parts)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_reproduce)
    return p


def select_parts(plan: StudyPlan, names: Sequence[str]) -> list[Part]:
    """The parts named: a part's name (``cartpole/dqn-s1/quantum``), or a prefix of names for
    every part under it (``cartpole/dqn-s1``, ``cartpole``).
    """
    parts = plan.parts()
    if not names:
        return parts

    def matches(part: Part, name: str) -> bool:
        return part.name == name or part.name.startswith(name.rstrip("/") + "/")

    chosen = [p for p in parts if any(matches(p, n) for n in names)]
    unknown = [n for n in names if not any(matches(p, n) for p in parts)]
    if unknown:
        raise ValueError(f"unknown part {unknown[0]!r}; parts: {', '.join(p.name for p in parts)}")
    return chosen


def only_learners(plan: StudyPlan, names: Sequence[str]) -> StudyPlan:
    """``plan`` with only the learners named (``ValueError`` naming an unknown one)."""
    known = [lp.name for lp in plan.learners]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown learner {unknown[0]!r}; learners: {', '.join(known)}")
    return replace(plan, learners=tuple(lp for lp in plan.learners if lp.name in names))


def cmd_reproduce(args: argparse.Namespace) -> int:
    """``cq2l reproduce``: run the study's parts and write the results."""
    from cq2l_ros.threads import limit_threads

    limit_threads()

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    if args.jobs < 1:
        return _bad("--jobs must be >= 1")
    if args.bag and not args.quick:
        return _bad("--bag goes with --quick (the full study's datasets come from cq2l_ros.datasets)")
    workdir = Path(args.workdir or ("runs/reproduce_quick" if args.quick else "runs/reproduce"))
    out = Path(args.out or (workdir / "results" if args.quick else "docs/results"))
    try:
        plan = quick_plan(args.bag) if args.quick else default_plan(every_learner=args.every_learner)
        if args.learners:
            plan = only_learners(plan, args.learners.split(","))
        parts = select_parts(plan, args.part)
    except (ImportError, ValueError) as err:
        return _bad(str(err))
    if args.list:
        missing = unavailable_learners(plan)
        for part in parts:
            n = len(part_runs(plan, part, "", missing))
            # A learner that cannot run here is named with its reason, not left as "0 runs".
            skipped = "".join(f"; {lp.name} skipped: {missing[lp.name]}"
                              for lp in part.learners(plan) if lp.name in missing)
            print(f"{part.name}: {n} runs of {part.env.steps} updates{skipped}")
        return 0
    if args.estimate:
        rows = estimate(plan, workdir, args.jobs, log=log)
        total = sum(r["wall_s"] for r in rows)
        for r in rows:
            print(f"{r['part']}: {r['runs']} runs, ~{r['wall_s'] / 3600:.2f} h at --jobs {r['jobs']} "
                  f"(training {r['run_cpu_s'] / 3600:.2f} core-h, test {r['test_cpu_s'] / 3600:.2f} core-h)")
        print(f"total: {sum(r['runs'] for r in rows)} runs, ~{total / 3600:.1f} h")
        if args.json:
            print(json.dumps(rows, indent=2))
        return 0
    finished = finished_parts(workdir)
    # What the results will report (the quick run: its own parts; else every finished part).
    planned = [p.name for p in parts] if args.quick else sorted({*finished, *([] if args.report_only else
                                                                                [p.name for p in parts])})
    unfinished = [name for name in planned if name not in finished]
    if args.report_only and (not planned or unfinished):
        return _bad(f"nothing to report: {'part ' + unfinished[0] + ' is not' if unfinished else 'no part is'} "
                    f"finished under {workdir / 'parts'} (run the parts first, or pass the --workdir that holds them)")
    lost = parts_lost(out, planned)  # checked before any part runs: hours of training never end in a refusal
    if lost and not args.replace_results:
        return _bad(f"{out} reports {len(lost)} part(s) that the new results would not ({', '.join(lost[:3])}): "
                    f"pass --replace-results to replace them, or choose another --out")
    started = time.perf_counter()
    if not args.report_only:
        for i, part in enumerate(parts, 1):
            log(f"part {i}/{len(parts)}: {part.name}")
            # The smoke run's runs are too short for stacking to pay for its set-up.
            run_part(plan, part, workdir, args.jobs, log, not (args.no_vectorise or args.quick),
                     Path(args.datasets) if args.datasets else None)
    names = [p.name for p in parts] if args.quick else finished_parts(workdir)
    result = write_results(workdir, out, names, not args.no_figures, log)
    result["wall_seconds"] = round(time.perf_counter() - started, 1)
    text = (f"reproduce: {len(result['parts'])} part(s) in {out} ({len(result['figures'])} figures), "
            f"{result['wall_seconds']:.0f}s")
    print(json.dumps(result, indent=2) if args.json else text)
    return 0


def parts_lost(out: Path, parts: Sequence[str]) -> list[str]:
    """The parts that the results in ``out`` (its ``parts.json``) report and ``parts`` do not:
    what writing the results of ``parts`` there would drop. ``[]`` for a new folder.
    """
    try:
        manifests = json.loads((out / "parts.json").read_text())
        reported = [m["part"] for m in manifests]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, TypeError, KeyError):  # unreadable: whatever it held would be replaced
        return [str(out / "parts.json")]
    return [name for name in reported if name not in set(parts)]


def _bad(message: str) -> int:
    print(f"cq2l reproduce: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """``python -m cq2l_ros.study``: ``cq2l reproduce`` until ``cli.py`` names it."""
    parser = argparse.ArgumentParser(prog="cq2l")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["reproduce", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
