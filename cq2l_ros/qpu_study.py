"""What a QPU deployment costs: test returns of trained policies against the shots per circuit
and the depolarizing noise a QPU would add, normalised between the random policy (0) and the
exact policy (1), beside the QPU time those shots take and a cloud job's round trip.

    python scripts/qpu_study.py                       # CartPole-v0 and Acrobot-v1, full sweep
    python scripts/qpu_study.py --quick               # a smoke run: tiny training, few episodes

Per environment: the policy ``cq2l train`` selects offline (``--select fqe``, held-out episodes
of the data, never the environment) with the settings of the environment's ``config/*.yaml``
(``max_updates`` as ``--steps``, every learner setting as its flag), then every point is played
on the protocol's *test* episodes of run seed 0 (``protocol.TEST``) by ``evaluation.policy_actor``,
the path of ``cq2l evaluate --shots N --noise MODEL``: the same episodes at every point, so the
points are paired. A decision runs networks A and B, each read out from ``shots`` measurements:
``2 x shots`` circuit executions.

Normalised score = (return - random) / (exact - random), per point the mean over episodes; its
95 % interval is a percentile bootstrap (numpy, ``BOOTSTRAP_REPS`` resamples) over the episodes,
resampled jointly for the point, the exact and the random policy (paired episodes), so the
interval includes the uncertainty of both ends of the scale.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros import protocol

#: Shots per circuit of the shot sweep (no noise).
SHOTS = (16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192)
#: Two-qubit depolarizing parameters of the noise sweep (after each CZ).
DEPOL_RATES = (0.0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05)
#: One-qubit depolarizing parameter as a share of the two-qubit one: one-qubit gates on
#: superconducting hardware err about ten times less often than two-qubit gates.
ONE_QUBIT_SHARE = 0.1
#: Shots per circuit of the noise sweep's sampled points (beside its exact-expectation ones).
NOISY_SHOTS = 1024
#: The normalised score a shot budget must keep.
TARGET_SCORE = 0.95
#: Bootstrap resamples of each interval, and the seed of the resampling.
BOOTSTRAP_REPS = 10_000
BOOTSTRAP_SEED = 0
#: First word of the seed of the random policy's action stream.
RANDOM_STREAM = 0x7A4D

#: QPU timing figures and where they come from. A shot is one execution of a circuit
#: including the reset before the next; the circuits here (5 layers, a CZ ring) run for a few
#: microseconds, so the repetition delay dominates a shot.
HARDWARE = {
    "seconds_per_shot": 250e-6,
    "seconds_per_shot_source": (
        "default_rep_delay 250 us (range 0-500 us) of IBM's ibm_sherbrooke (Eagle r3), as in Qiskit's snapshot "
        "of its configuration: github.com/Qiskit/qiskit-ibm-runtime, "
        "qiskit_ibm_runtime/fake_provider/backends/sherbrooke/conf_sherbrooke.json; the delay is inserted "
        "before every shot: https://quantum.cloud.ibm.com/docs/guides/repetition-rate-execution"
    ),
    "clops_h": {"ibm_fez, ibm_marrakesh (Heron r2)": 195_000, "ibm_torino (Heron r1)": 210_000,
                "ibm_sherbrooke (Eagle r3)": 30_000, "ibm_brisbane (Eagle r3)": 180_000},
    "clops_h_source": "IBM's published CLOPS_h figures (2025-02) as tabulated by "
                      "https://quantumbenchmarkzoo.org/content/system-level-benchmark/others/clops "
                      "(CLOPS: https://research.ibm.com/blog/circuit-layer-operations-per-second)",
    "job_overhead_seconds": 4.1,
    "job_overhead_source": (
        "IBM's job-time guide: a one-circuit two-qubit job is estimated at 4.1 quantum seconds "
        "(https://qiskit.github.io/documentation/pr-2009/guides/estimate-job-run-time); loading an experiment "
        "into the control instruments took ~15 s per job in 2018 "
        "(https://quantumcomputing.stackexchange.com/questions/3901/comparing-run-times-on-ibm-quantum-experience/16895)"
    ),
    "queue_source": (
        "fair-share queues of minutes to hours before a job starts: "
        "https://docs.olcf.ornl.gov/quantum/quantum_systems/ibm_quantum.html (queue policies); "
        "Ravi et al., Quantum Computing in the Cloud: Analyzing job and machine characteristics, IISWC 2021, "
        "https://arxiv.org/abs/2203.13121 (queueing of 6,000 IBM jobs)"
    ),
}

CSV_FIELDS = ("env_id", "sweep", "policy", "shots", "depol2", "depol1", "episodes", "mean_return", "std_return",
              "return_ci_low", "return_ci_high", "score", "score_ci_low", "score_ci_high",
              "circuits_per_decision", "qpu_seconds_per_decision", "eval_seconds")


@dataclass(frozen=True)
class EnvPlan:
    """Where an environment's policy comes from: its dataset and how it is made."""

    env_id: str
    #: A bag to train on; ``None``: collect one with ``collect_policy``.
    data: str | None
    collect_policy: str = "dqn"
    collect_steps: int = 100_000
    #: Collection seed (the README's datasets use 100).
    collect_seed: int = 100


def default_plans() -> dict[str, EnvPlan]:
    """CartPole-v0 on the bundled bag; Acrobot-v1 on 100,000 collected DQN steps."""
    from cq2l_ros.resources import BUNDLED_BAG

    return {"CartPole-v0": EnvPlan("CartPole-v0", str(BUNDLED_BAG)), "Acrobot-v1": EnvPlan("Acrobot-v1", None)}


@dataclass(frozen=True)
class Point:
    """One evaluation: a policy, its shots per circuit (0: exact expectations) and noise."""

    sweep: str  # "reference", "shots" or "noise"
    policy: str  # "exact", "random" or "trained"
    shots: int = 0
    depol2: float = 0.0
    depol1: float = 0.0

    @property
    def noisy(self) -> bool:
        """True if the circuit runs under noise (a density-matrix simulation: the costly points)."""
        return self.depol2 > 0 or self.depol1 > 0


def study_points(shots: tuple[int, ...] = SHOTS, rates: tuple[float, ...] = DEPOL_RATES,
                 noisy_shots: int = NOISY_SHOTS, one_qubit_share: float = ONE_QUBIT_SHARE) -> list[Point]:
    """The references (exact, random), the shot sweep and the noise sweep (exact expectations and
    ``noisy_shots`` per circuit at every rate).
    """
    points = [Point("reference", "exact"), Point("reference", "random")]
    points += [Point("shots", "trained", s) for s in shots]
    for read_out in (0, noisy_shots):
        points += [Point("noise", "trained", read_out, r, r * one_qubit_share) for r in rates]
    return points


# ---- policies -------------------------------------------------------------------------


def config_train_flags(env_id: str) -> list[str]:
    """``cq2l train`` flags of the environment's ``config/*.yaml``: ``max_updates`` as ``--steps``
    and every ``trainer_node`` parameter that is a learner setting as its flag
    (``learners.env_config_settings``).
    """
    from cq2l_ros.learners import env_config_settings, settings

    values = env_config_settings(env_id)
    flags = ["--steps", str(values["schedule_steps"])] if "schedule_steps" in values else []
    for setting in settings():
        if setting.name in values:
            flags += [setting.option, str(values[setting.name])]
    return flags


def _as_json(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` as its ``--json`` answer reads back (paths and other values as strings)."""
    return json.loads(json.dumps(data, default=str))


def prepare_policy(plan: EnvPlan, workdir: Path, extra_train_flags: list[str] | None = None,
                   collect_steps: int | None = None, log=print) -> dict[str, Any]:
    """The selected checkpoint of ``plan``'s environment: its dataset collected if needed, then
    ``cq2l train`` with the config's settings (and ``extra_train_flags``, which win) and
    ``--select fqe``. Work already done under ``workdir`` is reused. Returns where the
    checkpoint is and how it was made.
    """
    from cq2l_ros.app.collect import CollectRequest, collect
    from cq2l_ros.app.inprocess import run_quietly
    from cq2l_ros.app.train import option_pairs, request_from_options, train

    steps = collect_steps or plan.collect_steps
    data = plan.data
    collected = None
    if data is None:
        bag = workdir / f"{plan.env_id}_{plan.collect_policy}_{steps}_seed{plan.collect_seed}"
        if not bag.exists():
            log(f"collecting {bag.name} ...")
            start = time.perf_counter()
            made = run_quietly("collect", collect, CollectRequest(env=plan.env_id, steps=steps, policy=plan.collect_policy,
                                                                  seed=plan.collect_seed, out=str(bag), quiet=True))
            collected = _as_json(made.metadata)
            collected["seconds"] = round(time.perf_counter() - start, 1)
            (workdir / f"{bag.name}.json").write_text(json.dumps(collected, indent=2) + "\n")
        elif (workdir / f"{bag.name}.json").exists():
            collected = json.loads((workdir / f"{bag.name}.json").read_text())
        data = str(bag)
    flags = config_train_flags(plan.env_id) + list(extra_train_flags or [])
    run = workdir / f"train_{plan.env_id}"
    summary_path = run / "train_summary.json"
    if summary_path.exists() and json.loads(summary_path.read_text()).get("flags") == flags:
        summary = json.loads(summary_path.read_text())
    else:
        log(f"training on {plan.env_id}: cq2l train {data} {' '.join(flags)} --select fqe")
        start = time.perf_counter()
        request = request_from_options([data], [*option_pairs(flags), ("--select", "fqe")], str(run),
                                       overwrite=True, quiet=True)  # the flags changed: a new run
        summary = _as_json(run_quietly("train", train, request).summary)
        summary["flags"] = flags
        summary["seconds"] = round(time.perf_counter() - start, 1)
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return {"checkpoint": summary["selected"], "data": data, "collected": collected, "train": summary}


# ---- evaluation ------------------------------------------------------------------------


def random_actor(n_actions: int, seed: int = 0):
    """Uniformly random actions from a generator of its own."""
    rng = np.random.default_rng([RANDOM_STREAM, seed])
    return lambda obs: int(rng.integers(n_actions))


def evaluate_point(checkpoint: str, env_id: str, point: Point, episodes: int, seed: int = 0) -> dict[str, Any]:
    """Returns of ``point``'s policy on the first ``episodes`` test episodes of run seed ``seed``."""
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.evaluation import evaluate_policy, policy_actor
    from cq2l_ros.quantum.density import NoiseModel

    policy = GreedyPolicy(Checkpoint.load(checkpoint))
    if point.policy == "random":
        act = random_actor(policy.n_actions, seed)
    elif point.policy == "exact":
        act = policy_actor(policy)
    else:
        # The noise sweep's rate 0 goes through the noise path too: it must be the exact policy.
        noise = NoiseModel(depol1=point.depol1, depol2=point.depol2) if point.sweep == "noise" else None
        act = policy_actor(policy, point.shots, noise, seed)
    start = time.perf_counter()
    result = evaluate_policy(act, env_id, episodes, seed, protocol.TEST)
    return {"returns": result.returns, "seconds": time.perf_counter() - start}


def bootstrap_mean_ci(values: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean of ``values``."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), (reps, len(values)))
    lo, hi = np.percentile(values[idx].mean(axis=1), [2.5, 97.5])
    return float(lo), float(hi)


def normalised_score(returns: np.ndarray, exact: np.ndarray, random: np.ndarray, reps: int = BOOTSTRAP_REPS,
                     seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """``(score, ci_low, ci_high)``: (mean return - random) / (exact - random), the means over
    the first ``len(returns)`` episodes, which all three played (the same test episodes); the
    interval resamples those episodes jointly.
    """
    n = len(returns)
    point, top, bottom = (np.asarray(a[:n], dtype=float) for a in (returns, exact, random))
    span = top.mean() - bottom.mean()
    score = float((point.mean() - bottom.mean()) / span) if span != 0 else math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, (reps, n))
    spans = top[idx].mean(axis=1) - bottom[idx].mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        scores = (point[idx].mean(axis=1) - bottom[idx].mean(axis=1)) / spans
    scores = scores[np.isfinite(scores)]
    if scores.size == 0:
        return score, math.nan, math.nan
    lo, hi = np.percentile(scores, [2.5, 97.5])
    return score, float(lo), float(hi)


def qpu_seconds_per_decision(shots: int, seconds_per_shot: float = HARDWARE["seconds_per_shot"]) -> float:
    """QPU time of one decision: networks A and B, ``shots`` executions each (0 shots: none)."""
    return 2 * shots * seconds_per_shot


def smallest_budget(rows: list[dict[str, Any]], target: float = TARGET_SCORE, by: str = "score") -> int | None:
    """The smallest shots per circuit of the shot sweep from which on ``by`` (``score`` or
    ``score_ci_low``) stays >= ``target`` at every larger budget; ``None`` if none does.
    """
    sweep = sorted((r for r in rows if r["sweep"] == "shots"), key=lambda r: r["shots"])
    best = None
    for row in reversed(sweep):
        if not row[by] >= target:  # NaN counts as failing
            break
        best = row["shots"]
    return best


def control_period(env_id: str) -> float:
    """Seconds of simulated time per step of ``env_id`` (CartPole's ``tau``, Acrobot's ``dt``)."""
    from cq2l_ros.evaluation import make_env

    env = make_env(env_id)
    try:
        inner = env.unwrapped
        return float(getattr(inner, "tau", None) or inner.dt)
    finally:
        env.close()


def _shown(path: str | None) -> str | None:
    """``path`` relative to the working folder if it is inside it (results name no machine's paths)."""
    if path is None:
        return None
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _log_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _prepare_task(task: tuple) -> dict[str, Any]:
    return prepare_policy(*task, log=_log_stderr)


def _evaluate_task(task: tuple) -> tuple:
    env_id, checkpoint, point, episodes, seed = task
    return env_id, point, evaluate_point(checkpoint, env_id, point, episodes, seed)


def run_points(tasks: list[tuple], jobs: int, log=print) -> dict[tuple[str, Point], dict[str, Any]]:
    """Evaluate every ``(env_id, checkpoint, point, episodes, seed)``, ``jobs`` processes at a time."""
    results = {}
    done = 0
    if jobs <= 1:
        outcomes = map(_evaluate_task, tasks)
        pool = None
    else:
        pool = ProcessPoolExecutor(jobs)
        outcomes = pool.map(_evaluate_task, tasks)
    try:
        for env_id, point, outcome in outcomes:
            done += 1
            results[(env_id, point)] = outcome
            log(f"[{done}/{len(tasks)}] {env_id} {point.sweep} {point.policy} shots={point.shots} "
                f"depol2={point.depol2:g}: mean {np.mean(outcome['returns']):.1f} ({outcome['seconds']:.1f}s)")
    finally:
        if pool is not None:
            pool.shutdown()
    return results


def summarise(env_id: str, points: list[Point], results: dict, seconds_per_shot: float) -> list[dict[str, Any]]:
    """One CSV row per point of ``env_id``."""
    exact = np.asarray(results[(env_id, Point("reference", "exact"))]["returns"])
    rand = np.asarray(results[(env_id, Point("reference", "random"))]["returns"])
    rows = []
    for point in points:
        returns = np.asarray(results[(env_id, point)]["returns"], dtype=float)
        lo, hi = bootstrap_mean_ci(returns)
        score, s_lo, s_hi = normalised_score(returns, exact, rand)
        circuits = 0 if point.policy == "random" else 2
        rows.append({
            "env_id": env_id, "sweep": point.sweep, "policy": point.policy, "shots": point.shots,
            "depol2": point.depol2, "depol1": point.depol1, "episodes": len(returns),
            "mean_return": float(returns.mean()), "std_return": float(returns.std()),
            "return_ci_low": lo, "return_ci_high": hi, "score": score, "score_ci_low": s_lo, "score_ci_high": s_hi,
            "circuits_per_decision": circuits,
            "qpu_seconds_per_decision": qpu_seconds_per_decision(point.shots, seconds_per_shot) if circuits else 0.0,
            "eval_seconds": round(results[(env_id, point)]["seconds"], 2),
        })
    return rows


# ---- outputs ---------------------------------------------------------------------------


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Every point, one row each (``CSV_FIELDS``)."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def plot(rows: list[dict[str, Any]], out: Path, noisy_shots: int,
         seconds_per_shot: float = HARDWARE["seconds_per_shot"]) -> list[str]:
    """``score_vs_shots.png`` and ``score_vs_noise.png``: normalised score with 95 % bands, one
    line per environment. Needs matplotlib (``pip install matplotlib``); returns the files.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise RuntimeError("the figures need matplotlib: pip install matplotlib (or pass --no-plots)") from err
    envs = list(dict.fromkeys(r["env_id"] for r in rows))
    files = []

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for env_id in envs:
        sweep = sorted((r for r in rows if r["env_id"] == env_id and r["sweep"] == "shots"), key=lambda r: r["shots"])
        x = [r["shots"] for r in sweep]
        line, = ax.plot(x, [r["score"] for r in sweep], marker="o", label=env_id)
        ax.fill_between(x, [r["score_ci_low"] for r in sweep], [r["score_ci_high"] for r in sweep],
                        color=line.get_color(), alpha=0.2)
    ax.axhline(TARGET_SCORE, color="grey", linestyle="--", linewidth=1, label=f"{TARGET_SCORE:g}")
    ax.axhline(1.0, color="black", linewidth=0.5)
    ax.set_xscale("log", base=2)
    budgets = sorted({r["shots"] for r in rows if r["sweep"] == "shots"})
    ax.set_xticks(budgets, [str(b) for b in budgets], fontsize=8)
    per_ms = 2 * seconds_per_shot * 1e3  # ms of QPU time per shot per circuit, per decision
    top = ax.secondary_xaxis("top", functions=(lambda s: s * per_ms, lambda t: t / per_ms))
    top.set_xlabel(f"QPU time per decision, ms ({seconds_per_shot * 1e6:g} us per shot)", fontsize=9)
    ax.set_xlabel("shots per circuit (a decision runs 2 circuits)")
    ax.set_ylabel("normalised test score (random 0, exact 1)")
    ax.set_title("Finite shots, no noise (95% bootstrap CI)", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "score_vs_shots.png", dpi=110)
    plt.close(fig)
    files.append("score_vs_shots.png")

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    rates = sorted({100 * r["depol2"] for r in rows if r["sweep"] == "noise"})
    for k, env_id in enumerate(envs):
        color = f"C{k}"
        for read_out, style in ((0, "-"), (noisy_shots, "--")):
            sweep = sorted((r for r in rows if r["env_id"] == env_id and r["sweep"] == "noise" and r["shots"] == read_out),
                           key=lambda r: r["depol2"])
            if not sweep:
                continue
            x = [100 * r["depol2"] for r in sweep]
            label = f"{env_id}, " + ("exact expectations" if read_out == 0 else f"{read_out} shots")
            ax.plot(x, [r["score"] for r in sweep], style, color=color, marker="o" if read_out == 0 else "s", label=label)
            ax.fill_between(x, [r["score_ci_low"] for r in sweep], [r["score_ci_high"] for r in sweep],
                            color=color, alpha=0.12)
    ax.axhline(TARGET_SCORE, color="grey", linestyle="--", linewidth=1)
    ax.axhline(1.0, color="black", linewidth=0.5)
    ax.set_xscale("symlog", linthresh=0.1)
    ax.set_xticks(rates, [f"{r:g}" for r in rates])
    ax.set_xlabel(f"two-qubit depolarizing rate, % (one-qubit: {ONE_QUBIT_SHARE:g} of it)")
    ax.set_ylabel("normalised test score (random 0, exact 1)")
    ax.set_title("Depolarizing noise (95% bootstrap CI)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "score_vs_noise.png", dpi=110)
    plt.close(fig)
    files.append("score_vs_noise.png")
    return files


def build_parser() -> argparse.ArgumentParser:
    """The study's command line."""
    p = argparse.ArgumentParser(prog="qpu_study", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=None, help="environments (default CartPole-v0 Acrobot-v1; "
                   "--quick: CartPole-v0)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="ENV=PATH",
                   help="use this checkpoint for ENV instead of training one (repeatable)")
    p.add_argument("--data", action="append", default=[], metavar="ENV=BAG",
                   help="train ENV on this bag (default: CartPole-v0 the bundled bag, Acrobot-v1 collected)")
    p.add_argument("--collect-steps", type=int, default=None, help="steps of a collected dataset (default 100000)")
    p.add_argument("--train-steps", type=int, default=None, help="updates (default the config's max_updates)")
    p.add_argument("--episodes", type=int, default=100, help="test episodes per point (default 100)")
    p.add_argument("--noisy-episodes", action="append", default=[], metavar="ENV=N",
                   help="fewer test episodes for ENV's noisy points (the first N of the same episodes)")
    p.add_argument("--shots", default=",".join(map(str, SHOTS)), help="shots per circuit of the shot sweep")
    p.add_argument("--rates", default=",".join(map(str, DEPOL_RATES)), help="two-qubit depolarizing rates")
    p.add_argument("--noisy-shots", type=int, default=NOISY_SHOTS, help="shots of the noise sweep's sampled points "
                   f"(default {NOISY_SHOTS})")
    p.add_argument("--seconds-per-shot", type=float, default=HARDWARE["seconds_per_shot"],
                   help="QPU time of one shot, reset included (default 250e-6)")
    p.add_argument("--jobs", type=int, default=1, help="evaluation processes (default 1)")
    p.add_argument("--workdir", help="datasets and training runs (default runs/qpu; --quick: runs/qpu_quick)")
    p.add_argument("--out", help="CSV, JSON and figures (default docs/results/qpu; --quick: runs/qpu_quick/results, "
                   "so a smoke run never replaces the committed results)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--quick", action="store_true", help="smoke run: CartPole-v0, 300 updates, 3 episodes, "
                   "shots 16 and 1024, rates 0 and 0.01")
    return p


def _pairs(items: list[str], what: str) -> dict[str, str]:
    found = {}
    for item in items:
        env_id, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"qpu_study: error: {what} must look like ENV=VALUE, got {item!r}")
        found[env_id] = value
    return found


def run_study(args: argparse.Namespace, log=print) -> dict[str, Any]:
    """Prepare the policies, evaluate every point, write the CSV, the JSON and the figures."""
    started = time.perf_counter()
    envs = args.envs or (["CartPole-v0"] if args.quick else list(default_plans()))
    shots = tuple(int(s) for s in args.shots.split(","))
    rates = tuple(float(r) for r in args.rates.split(","))
    episodes = args.episodes
    train_flags = ["--steps", str(args.train_steps)] if args.train_steps else []
    if args.quick:
        shots, rates, episodes = (16, 1024), (0.0, 0.01), min(episodes, 3)
        train_flags = ["--steps", str(args.train_steps or 300), "--eval-every", "100", "--eval-episodes", "2",
                       "--checkpoint-every", "100", "--candidates", "1"]
    checkpoints = _pairs(args.checkpoint, "--checkpoint")
    data = _pairs(args.data, "--data")
    noisy_episodes = {k: int(v) for k, v in _pairs(args.noisy_episodes, "--noisy-episodes").items()}
    workdir = Path(args.workdir or ("runs/qpu_quick" if args.quick else "runs/qpu"))
    out = Path(args.out or (workdir / "results" if args.quick else "docs/results/qpu"))
    args.out = str(out)
    workdir.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    plans = default_plans()
    points = study_points(shots, rates, args.noisy_shots)
    policies = {env_id: {"checkpoint": checkpoints[env_id], "given": True} for env_id in envs if env_id in checkpoints}
    to_make = [EnvPlan(env_id, data[env_id]) if env_id in data else plans.get(env_id, EnvPlan(env_id, None))
               for env_id in envs if env_id not in checkpoints]
    made_args = [(plan, workdir, train_flags, args.collect_steps) for plan in to_make]
    if args.jobs > 1 and len(to_make) > 1:  # collecting and training, one environment per process
        with ProcessPoolExecutor(min(args.jobs, len(to_make))) as pool:
            made = list(pool.map(_prepare_task, made_args))
    else:
        made = [prepare_policy(*a, log=log) for a in made_args]
    policies.update({plan.env_id: policy for plan, policy in zip(to_make, made)})
    tasks = []
    for env_id in envs:
        for point in points:
            n = min(noisy_episodes.get(env_id, episodes), episodes) if point.noisy else episodes
            tasks.append((env_id, policies[env_id]["checkpoint"], point, n, 0))
    # Costly (noisy) points first, so the pool's last minutes are not one long task alone.
    tasks.sort(key=lambda t: (not t[2].noisy, t[0] != "Acrobot-v1"))
    results = run_points(tasks, args.jobs, log)
    rows = []
    for env_id in envs:
        rows += summarise(env_id, points, results, args.seconds_per_shot)
    write_csv(out / "points.csv", rows)
    per_env = {}
    for env_id in envs:
        env_rows = [r for r in rows if r["env_id"] == env_id]
        ref = {r["policy"]: r for r in env_rows if r["sweep"] == "reference"}
        budget = smallest_budget(env_rows)
        strict = smallest_budget(env_rows, by="score_ci_low")
        period = control_period(env_id)
        per_env[env_id] = {
            "checkpoint": _shown(policies[env_id]["checkpoint"]),
            "selected_updates": policies[env_id].get("train", {}).get("selected_updates"),
            "train_flags": policies[env_id].get("train", {}).get("flags"),
            "data": _shown(policies[env_id].get("data")),
            "collected": policies[env_id].get("collected"),
            "exact_return": ref["exact"]["mean_return"],
            "exact_ci": [ref["exact"]["return_ci_low"], ref["exact"]["return_ci_high"]],
            "random_return": ref["random"]["mean_return"],
            "random_ci": [ref["random"]["return_ci_low"], ref["random"]["return_ci_high"]],
            "episodes": episodes, "noisy_episodes": min(noisy_episodes.get(env_id, episodes), episodes),
            "smallest_shots_score_ge_target": budget,
            "smallest_shots_ci_low_ge_target": strict,
            "qpu_seconds_per_decision_at_budget": qpu_seconds_per_decision(budget, args.seconds_per_shot) if budget else None,
            "control_period_seconds": period,
            # One decision as a cloud job: its QPU time plus the job overhead alone (no queueing).
            "cloud_decision_seconds_at_least": (qpu_seconds_per_decision(budget, args.seconds_per_shot) if budget else 0.0)
            + HARDWARE["job_overhead_seconds"],
            "noise_rate_0_equals_exact": (results[(env_id, Point("noise", "trained"))]["returns"]
                                          == results[(env_id, Point("reference", "exact"))]["returns"]
                                          if 0.0 in rates else None),
        }
    summary = {
        "split": protocol.TEST, "run_seed": 0, "target_score": TARGET_SCORE, "shots": list(shots),
        "depol2_rates": list(rates), "one_qubit_share": ONE_QUBIT_SHARE, "noisy_shots": args.noisy_shots,
        "ci": f"95% percentile bootstrap over episodes (numpy, {BOOTSTRAP_REPS} resamples, paired with the exact "
              "and random policies' returns on the same episodes)",
        "circuits_per_decision": 2, "hardware": {**HARDWARE, "seconds_per_shot": args.seconds_per_shot},
        "environments": per_env, "quick": bool(args.quick), "options": vars(args),
        "wall_seconds": round(time.perf_counter() - started, 1),
    }
    figures = [] if args.no_plots else plot(rows, out, args.noisy_shots, args.seconds_per_shot)
    summary["figures"] = figures
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the study, print where the results went and the budgets found."""
    args = build_parser().parse_args(argv)
    try:
        summary = run_study(args, _log_stderr)
    except RuntimeError as err:
        print(f"qpu_study: error: {err}", file=sys.stderr)
        return 1
    for env_id, env in summary["environments"].items():
        print(f"{env_id}: exact {env['exact_return']:.1f}, random {env['random_return']:.1f}; score >= "
              f"{TARGET_SCORE:g} from {env['smallest_shots_score_ge_target']} shots per circuit "
              f"(CI low >= {TARGET_SCORE:g} from {env['smallest_shots_ci_low_ge_target']})")
    print(f"wrote {args.out}/points.csv, summary.json{''.join(', ' + f for f in summary['figures'])} "
          f"in {summary['wall_seconds']:.0f}s")
    return 0
