"""What makes the policy a run ends with stable across seeds, chosen on validation returns.

    CQ2L_THREADS=1 python scripts/stabilise.py --runs STUDY_WORKDIR/runs/cartpole/dqn-s1 \
        --runs STUDY_WORKDIR/runs/cartpole/random --episodes 50

(docs/results/stabilise.csv was written by ``--runs`` of the study's CartPole ``dqn-s1`` and ``dqn-s2``
parts, at batch 16, and ``--sweep`` of these sweeps, each as ``cq2l sweep BAG --learner cq2l --seeds 0:10
--eval-every 1000 --eval-episodes 10 --select fqe --vectorise`` plus: CartPole ``dqn-s1``/``dqn-s2``
``--batch-size 32,64 --steps 30000 --eval-every 1500 --checkpoint-every 6000``; Acrobot ``dqn-s1``
``--alpha 4.0 --encoding arctan --batch-size 16,32 --steps 20000 --checkpoint-every 4000``;
MountainCar ``energy-s1`` ``--alpha 4.0 --lambda-init data --batch-size 16,32 --steps 20000
--checkpoint-every 4000``, and at the new batch size ``--alpha 1.0,4.0 --lambda-init data --steps 60000
--eval-every 3000 --checkpoint-every 12000`` (folder ``mountaincar-energy-s1-long``); with
``--learners cq2l --episodes 20 --ensemble 3``.)

The script reads the study's tuning records (``run.json``) and candidate checkpoints of the given parts
and, per learner, for its default configuration (the grid's first) and every training seed,
builds the policy each rule below would serve, then plays it on the protocol's VALIDATION
episodes of that seed (``--episodes`` of them). No test return is read, here or by anything
this script calls. Rules:

- ``final``: the run's last checkpoint (what ``cq2l train`` served before any selection);
- ``fqe``: the default configuration's candidate with the highest FQE value (offline);
- ``qavg-K``: the mean Q-values of the last K candidates (an ensemble over training time);
- ``wavg-K``: one model whose parameters are the mean of the last K candidates' parameters;
- ``seeds-K`` (``--ensemble K``): every set of K training seeds' final checkpoints served as one
  policy (mean Q-values), each set on validation episodes of its own (its index as run seed). The sets share
  seeds, so their interval is not a confidence interval over independent runs.

Writes, per dataset, learner and rule, the interquartile mean of the seeds' validation returns
with a 95% stratified-bootstrap interval (rliable), the share of seeds (or seed sets) at the study's
per-seed goal (``protocol.GOALS``: CartPole 190, Acrobot -90, MountainCar -125) and the worst one, to
``docs/results/stabilise.csv``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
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


def goal_threshold(env_id: str) -> float:
    """A seed's return at the study's goal (``protocol.GOALS``: its per-seed part, else the IQM goal)."""
    goal_iqm, per_seed, _ = protocol.GOALS[env_id]
    return goal_iqm if per_seed is None else per_seed


def averaged_checkpoint(checkpoints: list[Checkpoint]) -> Checkpoint:
    """One checkpoint whose every parameter array is the mean over ``checkpoints``."""
    first = checkpoints[0]
    networks = {name: {key: np.mean([c.networks[name][key] for c in checkpoints], axis=0) for key in params}
                for name, params in first.networks.items()}
    return Checkpoint(first.architecture, networks, list(first.policy), dict(first.metadata), None, first.task)


def rule_policies(candidates: list[dict]) -> dict[str, Checkpoint]:
    """Per rule, the model it serves (candidates in update order); the mean-Q rules are the
    model ``cq2l ensemble`` writes."""
    loaded = [Checkpoint.load(c["path"]) for c in candidates]
    best = max(range(len(candidates)), key=lambda i: (candidates[i]["fqe"], candidates[i]["updates"]))
    rules = {"final": loaded[-1], "fqe": loaded[best]}
    for k in (2, 3, 5):
        if k <= len(loaded):
            rules[f"qavg-{k}"] = ensemble_checkpoint(loaded[-k:])
            rules[f"wavg-{k}"] = averaged_checkpoint(loaded[-k:])
    return rules


def validation_return(model: Checkpoint, env_id: str, run_seed: int, episodes: int) -> float:
    """Mean greedy return of ``model`` on ``episodes`` validation episodes of ``run_seed``."""
    served = GreedyPolicy(model)

    def act(_owners: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return np.argmax(served.q_values(obs), axis=1)

    return float(np.mean(evaluate_policies(act, env_id, [run_seed], episodes, protocol.VALIDATION)[0].returns))


def config_rows(records: dict[int, dict], learner: str, config: str, episodes: int,
                ensemble: int = 0) -> list[dict]:
    """Per rule, the validation statistics of one learner's configuration over its seeds (with
    ``ensemble`` > 1, also over every set of that many seeds, each served as one ensemble)."""
    from cq2l_ros.protocol import interval_estimates  # rliable underneath

    rows: list[dict] = []
    if not records:
        return rows
    env_id = next(iter(records.values()))["env_id"]
    returns: dict[str, dict[int, float]] = defaultdict(dict)
    for seed, record in sorted(records.items()):
        cands = sorted(record["candidates"], key=lambda c: c["updates"])
        for rule, model in rule_policies(cands).items():
            returns[rule][seed] = validation_return(model, env_id, seed, episodes)
    if ensemble > 1:  # every set of `ensemble` seeds' final checkpoints, served as one mean-Q policy
        from itertools import combinations

        finals = {seed: Checkpoint.load(max(r["candidates"], key=lambda c: c["updates"])["path"])
                  for seed, r in records.items()}
        for index, members in enumerate(combinations(sorted(finals), ensemble)):
            model = ensemble_checkpoint([finals[m] for m in members])  # what cq2l ensemble writes
            returns[f"seeds-{ensemble}"][index] = validation_return(model, env_id, index, episodes)
    dataset = next(iter(records.values()))["dataset"]
    for rule, per_seed in returns.items():
        values = np.array([per_seed[s] for s in sorted(per_seed)])
        est = interval_estimates(values)
        iqm, low, high = est["iqm"], est["ci_low"], est["ci_high"]
        rows.append({"dataset": dataset, "learner": learner, "config": config, "rule": rule,
                     "seeds": len(values), "validation_episodes": episodes,
                     "iqm": round(iqm, 2), "ci_low": round(low, 2), "ci_high": round(high, 2),
                     "seeds_at_goal": float(np.mean(values >= goal_threshold(env_id))),
                     "min": round(float(values.min()), 2)})
        print(f"{dataset:22s} {learner:8s} {config:16s} {rule:8s} IQM {iqm:7.1f} [{low:6.1f},{high:6.1f}] "
              f"at goal {rows[-1]['seeds_at_goal']:.2f} min {values.min():6.1f}", flush=True)
    return rows


def sweep_records(folder: Path) -> dict[str, dict[int, dict]]:
    """The members of a ``cq2l sweep`` folder as study-like records, by configuration and seed
    (member ``learner-cq2l_batch-size-64_seed-3``: configuration ``batch-size-64``)."""
    from cq2l_ros.study import _cq2l_candidates

    found: dict[str, dict[int, dict]] = defaultdict(dict)
    for member in sorted(p for p in folder.iterdir() if (p / "selection.json").exists()):
        head, _, seed = member.name.rpartition("_seed-")
        learner_part, _, config = head.partition("_")
        env_id = Checkpoint.load(member / "checkpoint.json").metadata["env_id"]
        found[config or "base"][int(seed)] = {
            "env_id": env_id, "dataset": folder.name, "learner": learner_part.removeprefix("learner-"),
            "candidates": _cq2l_candidates(member)}
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", action="append", default=[], help="a study part's runs folder (repeatable)")
    parser.add_argument("--sweep", action="append", default=[],
                        help="a `cq2l sweep --select fqe` folder: every member is a configuration x seed (repeatable)")
    parser.add_argument("--episodes", type=int, default=50, help="validation episodes per seed")
    parser.add_argument("--learners", default="cq2l,cq2l_d,cq2l_c,vqdqn")
    parser.add_argument("--all-configs", action="store_true", help="every configuration, not only the default")
    parser.add_argument("--ensemble", type=int, default=0, help="also score every set of this many seeds' final "
                        "checkpoints served together (rule seeds-K; one row per set)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "stabilise.csv"))
    args = parser.parse_args(argv)
    wanted = args.learners.split(",")
    rows = []
    for folder in map(Path, args.runs):
        by_learner: dict[str, dict[int, dict]] = defaultdict(dict)
        for path in sorted(folder.glob("*/*/seed-*/run.json")):
            record = json.loads(path.read_text())
            if record["learner"] in wanted:
                by_learner[record["learner"]].setdefault(record["config"], {})[record["seed"]] = record
        for learner, configs in sorted(by_learner.items()):
            from cq2l_ros.study import default_plan

            grid = default_plan().learner(learner).grid_labels()
            for config in grid if args.all_configs else grid[:1]:
                rows += config_rows(configs.get(config, {}), learner, config, args.episodes, args.ensemble)
    for folder in map(Path, args.sweep):
        for config, records in sorted(sweep_records(folder).items()):
            rows += config_rows(records, records[min(records)]["learner"], config, args.episodes, args.ensemble)
    if not rows:
        parser.error("no runs found under --runs / --sweep")
    out = Path(args.out)
    write_csv(out, rows)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
