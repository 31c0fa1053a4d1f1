"""FQE's evaluation discount, chosen on validation returns: which discount, budget and states
make Fitted Q Evaluation rank a study's candidate policies as their returns do.

    CQ2L_THREADS=1 python scripts/fqe_horizon.py --runs STUDY_WORKDIR/runs/cartpole/dqn-s1

reads every ``run.json`` under ``--runs`` (a study's tuning records: per candidate checkpoint
its update count and its validation return, the curve's point on the protocol's validation
episodes), the held-out episodes of the runs' dataset (``protocol.holdout_split``, the
transitions the criterion may see) and the candidate checkpoints, and nothing else: no test
return is read, here or by anything this script calls. For every variant (evaluation discount
x FQE iterations, value at the episodes' first states or mean over all held-out states) it
writes to ``docs/results/fqe_horizon.csv``, per learner and over all candidates, the Spearman
correlation between the FQE value and the validation return, and the validation return of the
candidate the variant would select per (learner, seed) among every configuration's candidates
(highest value; ties to the later checkpoint, as ``study.choose``): its interquartile mean over
the seeds with a 95% stratified-bootstrap interval (rliable) and the fraction of seeds at or
above the task's solved return. The ``oracle`` rows select on the validation return itself.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()  # before numpy loads its BLAS

import numpy as np  # noqa: E402

from cq2l_ros import protocol  # noqa: E402
from cq2l_ros.checkpoint import Checkpoint  # noqa: E402
from cq2l_ros.data.minari_io import read_datasets  # noqa: E402
from cq2l_ros.envs import env_spec  # noqa: E402
from cq2l_ros.selection import FQEConfig, checkpoint_q_values, fitted_q_evaluations, spearman  # noqa: E402
from cq2l_ros.study import write_csv  # noqa: E402

LEARNER_GAMMA = 0.99  # every study learner's discount
#: name -> (horizon multiple k of the discount 1 - 1 / (k T); 0: the learner's 0.99, FQE iterations)
VARIANTS = {
    "gamma0.99-it300": (0, 300),  # the criterion before this study: the learner's discount
    "1-1/T-it300": (1, 300),
    "1-1/2T-it300": (2, 300),
    "1-1/2T-it600": (2, 600),
    "1-1/5T-it600": (5, 600),
}
COLUMNS = ("variant", "discount", "iterations", "states", "learner", "candidates", "seeds", "spearman_validation",
           "selected_validation_iqm", "ci_low", "ci_high", "selected_solved_fraction", "fqe_seconds")


def read_records(runs: Path) -> list[dict]:
    """Per candidate of every run under ``runs``: learner, config, seed, updates, checkpoint
    path and validation return (only these fields of ``run.json`` are kept).
    """
    records = []
    for path in sorted(runs.glob("**/run.json")):
        run = json.loads(path.read_text())
        for cand in run["candidates"]:
            records.append({"env_id": run["env_id"], "learner": run["learner"], "config": run["config"],
                            "seed": int(run["seed"]), "updates": int(cand["updates"]),
                            "path": str(path.parent / "candidates" / f"checkpoint_{cand['updates']}.json"),
                            "validation_return": float(cand["validation_return"]), "recorded_fqe": cand.get("fqe")})
    if not records:
        raise SystemExit(f"no run.json under {runs}")
    return records


class CachedPolicy:
    """The greedy policy of a checkpoint, its actions on each batch computed once (every
    variant asks for the same held-out observations).
    """

    def __init__(self, q_values: Callable[[np.ndarray], np.ndarray]) -> None:
        self.q_values, self.cache = q_values, {}

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.ascontiguousarray(obs, dtype=float)
        key = (obs.shape, hashlib.blake2b(obs.tobytes(), digest_size=16).digest())
        if key not in self.cache:
            self.cache[key] = np.argmax(self.q_values(obs), axis=1)
        return self.cache[key]


def iqm_row(selected: list[float], solved: float) -> dict[str, float]:
    """IQM with its 95% interval of the selected validation returns, and the solved fraction."""
    estimate = protocol.interval_estimates(np.asarray(selected))
    return {"selected_validation_iqm": round(estimate["iqm"], 2), "ci_low": round(estimate["ci_low"], 2),
            "ci_high": round(estimate["ci_high"], 2),
            "selected_solved_fraction": round(float(np.mean(np.asarray(selected) >= solved)), 3)}


def selected_returns(records: list[dict], key: str) -> dict[str, list[float]]:
    """Per learner, the validation return of the candidate ``key`` selects per seed."""
    configs = sorted({r["config"] for r in records})
    groups = defaultdict(list)
    for r in records:
        groups[(r["learner"], r["seed"])].append(r)
    chosen = defaultdict(list)
    for (learner, _), items in sorted(groups.items()):
        best = max(items, key=lambda r: (r[key], r["updates"], -configs.index(r["config"])))
        chosen[learner].append(best["validation_return"])
    return chosen


def summary_rows(records: list[dict], key: str, solved: float, base: dict) -> list[dict]:
    """The rows of one variant: per learner and over all."""
    chosen = selected_returns(records, key)
    rows = []
    for learner in [*sorted(chosen), "all"]:
        mine = [r for r in records if learner in ("all", r["learner"])]
        selected = [v for name, values in chosen.items() if learner in ("all", name) for v in values]
        rho = spearman([r[key] for r in mine], [r["validation_return"] for r in mine])
        rows.append({**base, "learner": learner, "candidates": len(mine), "seeds": len(selected),
                     "spearman_validation": round(rho, 3), **iqm_row(selected, solved)})
    return rows


def main(argv: list[str] | None = None) -> int:
    """Score every candidate by every variant and write the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, required=True, help="a study part's runs folder (its run.json files)")
    parser.add_argument("--bag", help="the runs' dataset (default: the one the first checkpoint names)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "fqe_horizon.csv")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS),
                        help="the variants to compute (rows of others already in --out are kept)")
    parser.add_argument("--groups", type=int, default=0, help="only the first N (learner, seed) groups (smoke)")
    parser.add_argument("--reuse-recorded", action="store_true",
                        help="take the gamma0.99-it300 initial-state values from run.json (the study computed "
                             "them with the same FQE, equal to this script's to the last bit) instead of again")
    args = parser.parse_args(argv)

    records = read_records(args.runs)
    env_ids = {r["env_id"] for r in records}
    if len(env_ids) != 1:
        raise SystemExit(f"one environment per runs folder, got {sorted(env_ids)}")
    spec = env_spec(env_ids.pop())
    checkpoints = {r["path"]: Checkpoint.load(r["path"]) for r in records}
    bag = args.bag or checkpoints[records[0]["path"]].metadata["dataset"][0]
    data = read_datasets([bag], spec.obs_dim, spec.n_actions).transitions
    _, held_out = protocol.holdout_split(data)
    groups = defaultdict(list)
    for r in records:
        groups[(r["learner"], r["seed"])].append(r)
    keys = sorted(groups)[: args.groups] if args.groups else sorted(groups)
    records = [r for k in keys for r in groups[k]]
    policies = {r["path"]: CachedPolicy(checkpoint_q_values(checkpoints[r["path"]])) for r in records}
    print(f"{len(records)} candidates in {len(keys)} (learner, seed) groups; {len(held_out)} held-out transitions "
          f"in {len(held_out.episode_bounds())} episodes; T = {spec.max_episode_steps}", flush=True)

    # The table is resumable: rows of variants this invocation does not compute are kept.
    rows = [] if not args.out.exists() else [
        row for row in csv.DictReader(open(args.out)) if row["variant"] not in ("oracle", *args.variants)]
    for name in args.variants:
        multiple, iterations = VARIANTS[name]
        discount = LEARNER_GAMMA if multiple == 0 else 1.0 - 1.0 / (multiple * spec.max_episode_steps)
        config = FQEConfig(iterations=iterations)
        started = time.perf_counter()
        if name == "gamma0.99-it300" and args.reuse_recorded:
            for r in records:
                r[f"{name}/initial"], r[f"{name}/all"] = float(r["recorded_fqe"]), None
            keys_to_score = []
        else:
            keys_to_score = keys
        for key in keys_to_score:
            items = groups[key]
            results = fitted_q_evaluations([policies[r["path"]] for r in items], held_out, [discount] * len(items),
                                           config, spec.n_actions)
            for r, result in zip(items, results):
                r[f"{name}/initial"], r[f"{name}/all"] = result.value, result.all_states_value
        seconds = time.perf_counter() - started
        if keys_to_score and multiple == 0 and iterations == FQEConfig().iterations and all(
                r["recorded_fqe"] is not None for r in records):
            gap = max(abs(r[f"{name}/initial"] - r["recorded_fqe"]) for r in records)
            print(f"  {name}: largest difference from the study's recorded FQE {gap:.2e}", flush=True)
        for states in ("initial", "all"):
            if any(r[f"{name}/{states}"] is None for r in records):
                continue
            base = {"variant": name, "discount": round(discount, 6), "iterations": iterations, "states": states,
                    "fqe_seconds": round(seconds, 1)}
            rows.extend(summary_rows(records, f"{name}/{states}", spec.solved_return, base))
        overall = [row for row in rows if row["variant"] == name and row["learner"] == "all"]
        print(f"  {name} ({seconds:.0f} s): " + "; ".join(
            f"{row['states']}: spearman {row['spearman_validation']}, selected IQM {row['selected_validation_iqm']}"
            for row in overall), flush=True)
        write_table(args.out, rows, records, spec.solved_return)  # after each variant: partial results kept
    print(f"wrote {args.out}")
    return 0


def write_table(out: Path, rows: list[dict], records: list[dict], solved: float) -> None:
    """The variants' rows and the oracle's."""
    oracle = summary_rows(records, "validation_return", solved,
                          {"variant": "oracle", "discount": "", "iterations": "", "states": "", "fqe_seconds": ""})
    out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out, [*rows, *oracle], COLUMNS)


if __name__ == "__main__":
    raise SystemExit(main())
