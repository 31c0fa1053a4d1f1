"""Seed ensembles on TEST episodes, for finished study parts (run after every choice is made).

    CQ2L_THREADS=1 python scripts/ensemble_test.py --workdir STUDY_WORKDIR --part cartpole/dqn-s3 \
        --part cartpole/expert --ensemble 3

For each part's learner (``--learners``, default cq2l) and its default configuration (the first of
the study's grid on that environment, what ``cq2l train`` runs), every set of ``--ensemble``
training seeds' final checkpoints is served as one model (``checkpoint.ensemble_checkpoint``,
what ``cq2l ensemble`` writes) and played on ``--episodes`` test episodes of its own (its index
as the run seed of ``protocol.TEST``). Beside it, each seed's final checkpoint alone on its own
test episodes (the study's ``default`` rule). Nothing here chooses: the recipe (batch size,
ensemble size) was fixed on validation episodes (``scripts/stabilise.py``) before this runs.
Writes ``docs/results/ensemble_test.csv``: per part, learner and policy (``single`` or
``seeds-K``) the IQM over seeds or sets, the share at the study's per-seed goal and the worst.
The sets share seeds: no confidence interval is given for them.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from itertools import combinations
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()  # before numpy loads its BLAS

import numpy as np  # noqa: E402

from cq2l_ros import protocol  # noqa: E402
from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy, ensemble_checkpoint  # noqa: E402
from cq2l_ros.evaluation import evaluate_policies  # noqa: E402
from cq2l_ros.study import write_csv  # noqa: E402


def test_return(policy: GreedyPolicy, env_id: str, run_seed: int, episodes: int) -> float:
    """Mean greedy return of ``policy`` on ``episodes`` test episodes of ``run_seed``."""

    def act(_owners: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return np.argmax(policy.q_values(obs), axis=1)

    return float(np.mean(evaluate_policies(act, env_id, [run_seed], episodes, protocol.TEST)[0].returns))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True, help="the study's work folder")
    parser.add_argument("--part", action="append", required=True, help="a finished part's data name, e.g. cartpole/dqn-s3")
    parser.add_argument("--learners", default="cq2l")
    parser.add_argument("--ensemble", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "ensemble_test.csv"))
    parser.add_argument("--append", action="store_true", help="keep the rows of other parts already in --out")
    args = parser.parse_args(argv)
    from cq2l_ros.study import default_plan, select_parts

    plan = default_plan()
    rows = []
    for name in args.part:
        part = select_parts(plan, [name])[0]
        env_id, base = part.env.env_id, part.env.base_flags
        goal_iqm, per_seed, _ = protocol.GOALS[env_id]
        threshold = goal_iqm if per_seed is None else per_seed
        for learner in args.learners.split(","):
            config = plan.learner(learner).grid_labels(base)[0]
            folder = Path(args.workdir) / "runs" / part.data_name / learner / config
            finals = {}
            for path in sorted(folder.glob("seed-*/run.json")):
                record = json.loads(path.read_text())
                finals[record["seed"]] = Checkpoint.load(max(record["candidates"], key=lambda c: c["updates"])["path"])
            if len(finals) < args.ensemble:
                print(f"{name} {learner}: {len(finals)} finished seeds, skipped", file=sys.stderr)
                continue
            single = [test_return(GreedyPolicy(c), env_id, seed, args.episodes) for seed, c in sorted(finals.items())]
            sets = [test_return(GreedyPolicy(ensemble_checkpoint([finals[m] for m in members])), env_id, index,
                                args.episodes)
                    for index, members in enumerate(combinations(sorted(finals), args.ensemble))]
            for policy, values in (("single", single), (f"seeds-{args.ensemble}", sets)):
                values = np.asarray(values)
                est = protocol.interval_estimates(values)
                rows.append({"part": part.data_name, "env_id": env_id, "learner": learner, "config": config,
                             "policy": policy, "count": len(values), "test_episodes": args.episodes,
                             "iqm": round(est["iqm"], 2), "at_goal": round(float(np.mean(values >= threshold)), 3),
                             "min": round(float(values.min()), 2)})
                print(" ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)
    out = Path(args.out)
    if args.append and out.exists():
        done = {row["part"] for row in rows}
        with out.open() as f:
            rows = [row for row in csv.DictReader(f) if row["part"] not in done] + rows
    write_csv(out, rows)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
