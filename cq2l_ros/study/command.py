"""``cq2l reproduce``: a part end to end, the cost estimate and the command."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cq2l_ros.fileio import write_atomic
from cq2l_ros.study.choose import choose
from cq2l_ros.study.plan import DatasetPlan, Part, StudyPlan, default_plan, part_runs, quick_plan, unavailable_learners
from cq2l_ros.study.report import finished_parts, write_results
from cq2l_ros.study.test import test_returns
from cq2l_ros.study.tune import _split_data, candidate_q_values, refresh_fqe, tune, tune_run

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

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
