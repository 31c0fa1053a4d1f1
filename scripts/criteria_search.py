"""Offline selection criteria and within-seed ensembles that might replace ``fqe_final``, on validation returns only.

    CQ2L_THREADS=1 python scripts/criteria_search.py --runs STUDY_WORKDIR/runs/cartpole/dqn-s1 \
        --runs STUDY_WORKDIR/runs/cartpole/dqn-s2 --runs STUDY_WORKDIR/runs/cartpole/random \
        --runs STUDY_WORKDIR/runs/acrobot/dqn-s1 --runs STUDY_WORKDIR/runs/mountaincar/energy-s1 \
        --datasets DATASETS --episodes 20

(the command that wrote ``docs/results/criteria_search.csv`` and ``docs/results/criteria_spearman.csv``,
on the study's five *choice datasets*, the only ones any choice may look at; the script refuses
others unless ``--other-datasets``.)

For every study part's runs folder given, the script reads CQ2L's tuning records (``run.json``:
per training seed and configuration, 5 candidate checkpoints with their FQE value, minus held-out
TD loss and *validation* return) and the part's bag. On the bag's held-out states (``study._split_data``)
it computes, per candidate, three more offline features of its greedy policy:

- ``data_agree``: the share of held-out states where the greedy action is the data's action;
- ``prev_agree``: the share where it equals the previous checkpoint's greedy action (none for a
  run's first candidate);
- ``margin``: the mean gap between the best and the second-best Q-value.

Two kinds of rule choose, per seed, among the candidates of every configuration of that seed:

- ``feature-rule``: one candidate, picked by the rank sum of features (``rank_sum_pick``) among the
  configurations' final checkpoints (``*_final``) or among all checkpoints (``*_all``);
  ``fqe_lastK_final`` serves the final checkpoint of the configuration whose last K candidates have
  the highest mean FQE. ``fqe_final`` and ``fqe_all`` are the study's own ``study.choose``. Scored by
  the chosen candidate's *recorded* validation return (the study's 10 validation episodes).
- ``ensemble``: several checkpoints of the seed served as ONE mean-Q model
  (``checkpoint.ensemble_checkpoint``, what ``cq2l ensemble`` writes): the two configurations with the
  highest final FQE, every configuration's final, and the FQE-chosen configuration's last 2 or 3
  checkpoints; plus ``fqe_final`` alone. Each is played on ``--episodes`` validation episodes of the
  seed (``stabilise.validation_return``).

The two kinds are different measurements (10 recorded vs ``--episodes`` played episodes, column
``validation_episodes``); each holds ``fqe_final`` as its own baseline. No test episode is read, here
or by anything this script calls.

Writes ``--out`` (one row per dataset and rule: seeds, mean validation return, share of seeds at the
study's per-seed goal ``stabilise.goal_threshold``, worst seed's return; then per rule the row
"mean over the datasets", with ``beats_fqe_final``) and ``--spearman-out`` (per dataset and
feature, the Spearman correlation, ``selection.spearman``, of that feature with the recorded
validation return over every candidate that has it).

Conclusion rule: a rule would replace ``fqe_final`` only if, against the ``fqe_final`` row of its own
kind, it beats it on the mean validation return over the datasets AND on the mean share of seeds at the
goal (``beats_fqe_final`` = yes).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()  # before numpy loads its BLAS

import numpy as np  # noqa: E402
from stabilise import goal_threshold, validation_return  # noqa: E402

from cq2l_ros.checkpoint import Checkpoint, ensemble_checkpoint  # noqa: E402
from cq2l_ros.envs import env_spec  # noqa: E402
from cq2l_ros.selection import _ranks, spearman  # noqa: E402
from cq2l_ros.study import (  # noqa: E402
    EVAL_EPISODES,
    _finite,
    _split_data,
    candidate_q_values,
    choose,
    default_plan,
    part_name,
    write_csv,
)

#: The datasets every choice of the study looked at (README, "What was chosen, and on what").
CHOICE_DATASETS = ("cartpole/dqn-s1", "cartpole/dqn-s2", "cartpole/random", "acrobot/dqn-s1", "mountaincar/energy-s1")
FEATURES = ("fqe", "td", "data_agree", "prev_agree", "margin")
#: Feature rules by rank sum: (rule, features, among the finals only). The first feature breaks ties.
RANK_RULES = (
    ("td_final", ("td",), True),
    ("fqe+td_final", ("fqe", "td"), True),
    ("stable_final", ("prev_agree",), True),
    ("data_final", ("data_agree",), True),
    ("fqe+stable_final", ("fqe", "prev_agree"), True),
    ("fqe+data_final", ("fqe", "data_agree"), True),
    ("fqe+stable+data_final", ("fqe", "prev_agree", "data_agree"), True),
    ("fqe+stable_all", ("fqe", "prev_agree"), False),
)
LAST_K = (2, 3, 5)
MEAN_ROW = "mean over the datasets"
COLUMNS = ("dataset", "rule", "kind", "validation_episodes", "seeds", "mean_validation_return", "at_goal",
           "worst_seed_return", "beats_fqe_final")


def rank_sum_pick(items: Sequence[dict], keys: Sequence[str]) -> dict:
    """The item with the highest sum of its ranks in ``keys`` (each ascending, ties sharing their mean
    rank, missing or non-finite values lowest). Ties go to the higher rank in ``keys[0]``, then to the
    later checkpoint (``updates``), then to the earlier configuration (``order``), as ``study.choose``.
    """
    ranks = [_ranks(np.array([_finite(item.get(key)) for item in items])) for key in keys]
    score = np.sum(ranks, axis=0)
    best = max(range(len(items)), key=lambda i: (score[i], ranks[0][i], items[i]["updates"], -items[i]["order"]))
    return items[best]


def greedy_features(q: np.ndarray, data_actions: np.ndarray, previous: np.ndarray | None) -> dict[str, float]:
    """``data_agree``, ``prev_agree`` (NaN without a ``previous`` greedy policy) and ``margin`` of the
    Q-values ``q`` (states x actions) of one candidate on held-out states."""
    greedy = np.argmax(q, axis=1)
    top2 = np.sort(q, axis=1)[:, -2:]
    return {"data_agree": float(np.mean(greedy == data_actions)),
            "prev_agree": float(np.mean(greedy == previous)) if previous is not None else math.nan,
            "margin": float(np.mean(top2[:, 1] - top2[:, 0]))}


def learner_records(folder: Path, learner: str) -> tuple[list[dict], list[str]]:
    """The learner's tuning records of one part's runs folder and its configurations in grid order."""
    records = [json.loads(p.read_text()) for p in sorted(folder.glob(f"{learner}/*/seed-*/run.json"))]
    if not records:
        raise SystemExit(f"no {learner} run.json under {folder}")
    plan = default_plan()
    return records, plan.learner(learner).grid_labels(plan.env(records[0]["env_id"]).base_flags)


def candidates_with_features(records: Sequence[dict], grid: list[str], datasets_root: Path) -> list[dict]:
    """Every candidate of ``records`` with its seed, configuration, grid ``order``, ``position`` in its
    run (0 = first) and the held-out features of ``greedy_features``."""
    env_id, dataset = records[0]["env_id"], records[0]["dataset"]
    plan = default_plan().dataset(env_id, dataset)
    _, held = _split_data(str(plan.path(datasets_root)), env_id)
    n_actions = env_spec(env_id).n_actions
    out = []
    for record in records:
        previous = None
        for position, cand in enumerate(sorted(record["candidates"], key=lambda c: c["updates"])):
            q = np.asarray(candidate_q_values(cand["path"], n_actions)(held.obs), dtype=float)
            out.append({**cand, **greedy_features(q, held.actions, previous), "seed": record["seed"],
                        "config": record["config"], "order": grid.index(record["config"]), "position": position})
            previous = np.argmax(q, axis=1)
    return out


def feature_choices(records: Sequence[dict], grid: list[str], cands: Sequence[dict]) -> dict[str, dict[int, dict]]:
    """Per feature rule and seed, the chosen candidate."""
    learner = records[0]["learner"]
    by_path = {c["path"]: c for c in cands}
    chosen: dict[str, dict[int, dict]] = defaultdict(dict)
    for pick in choose(records, {learner: grid}):  # the study's own rules
        if pick["rule"] in ("fqe_final", "fqe"):
            chosen["fqe_all" if pick["rule"] == "fqe" else "fqe_final"][pick["seed"]] = by_path[pick["path"]]
    by_seed: dict[int, list[dict]] = defaultdict(list)
    for cand in cands:
        by_seed[cand["seed"]].append(cand)
    for seed, items in sorted(by_seed.items()):
        finals = [max((c for c in items if c["order"] == o), key=lambda c: c["updates"])
                  for o in sorted({c["order"] for c in items})]
        for rule, keys, finals_only in RANK_RULES:
            pool = finals if finals_only else [c for c in items if all(math.isfinite(c[k]) for k in keys)]
            chosen[rule][seed] = rank_sum_pick(pool, keys)
        for k in LAST_K:
            last_mean = {f["order"]: float(np.mean([c["fqe"] for c in sorted(
                (c for c in items if c["order"] == f["order"]), key=lambda c: c["updates"])[-k:]]))
                for f in finals}
            chosen[f"fqe_last{k}_final"][seed] = rank_sum_pick([{**f, "fqe_lastk": last_mean[f["order"]]}
                                                                 for f in finals], ["fqe_lastk"])
    return chosen


def ensemble_returns(records: Sequence[dict], chosen_final: dict[int, dict], episodes: int) -> dict[str, dict[int, float]]:
    """Per ensemble rule and seed, the validation return of the model it serves (``fqe_final`` alone too)."""
    env_id = records[0]["env_id"]
    runs: dict[int, dict[str, list[dict]]] = defaultdict(dict)
    for record in records:
        runs[record["seed"]][record["config"]] = sorted(record["candidates"], key=lambda c: c["updates"])
    out: dict[str, dict[int, float]] = defaultdict(dict)
    for seed, configs in sorted(runs.items()):
        first = chosen_final[seed]["config"]  # study.choose's fqe_final, ties resolved as it resolves them
        others = sorted((c for c in configs if c != first), key=lambda c: -_finite(configs[c][-1]["fqe"]))
        order = [first, *others]
        finals = {c: Checkpoint.load(configs[c][-1]["path"]) for c in order}
        models = {"fqe_final": finals[first],
                  "meanq_top2_fqe_finals": ensemble_checkpoint([finals[c] for c in order[:2]]),
                  "meanq_all_finals": ensemble_checkpoint([finals[c] for c in order]),
                  "meanq_fqe_config_last2": ensemble_checkpoint([Checkpoint.load(c["path"]) for c in configs[first][-2:]]),
                  "meanq_fqe_config_last3": ensemble_checkpoint([Checkpoint.load(c["path"]) for c in configs[first][-3:]])}
        for rule, model in models.items():
            out[rule][seed] = validation_return(model, env_id, seed, episodes)
        print(f"  seed {seed}: " + " ".join(f"{r}={v[seed]:.1f}" for r, v in out.items()), flush=True)
    return out


def rule_row(dataset: str, rule: str, kind: str, episodes: int, per_seed: dict[int, float], goal: float) -> dict:
    """One (dataset, rule) row of the CSV from the per-seed validation returns."""
    values = np.array([per_seed[s] for s in sorted(per_seed)], dtype=float)
    return {"dataset": dataset, "rule": rule, "kind": kind, "validation_episodes": episodes, "seeds": len(values),
            "mean_validation_return": round(float(values.mean()), 2), "at_goal": round(float(np.mean(values >= goal)), 2),
            "worst_seed_return": round(float(values.min()), 2)}


def mean_rows(rows: Sequence[dict]) -> list[dict]:
    """Per (kind, rule), the mean over the datasets of the mean return and the share at goal, and
    whether it beats that kind's ``fqe_final`` on both."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for row in rows:
        groups[(row["kind"], row["rule"])].append(row)
    means = {key: (float(np.mean([r["mean_validation_return"] for r in rs])), float(np.mean([r["at_goal"] for r in rs])))
             for key, rs in groups.items()}
    out = []
    for (kind, rule), rs in groups.items():
        ret, goal = means[(kind, rule)]
        base = means.get((kind, "fqe_final"))
        beats = "" if rule == "fqe_final" or base is None else ("yes" if ret > base[0] and goal > base[1] else "no")
        out.append({"dataset": MEAN_ROW, "rule": rule, "kind": kind, "validation_episodes": rs[0]["validation_episodes"],
                    "seeds": sum(r["seeds"] for r in rs), "mean_validation_return": round(ret, 2),
                    "at_goal": round(goal, 2), "worst_seed_return": None, "beats_fqe_final": beats})
    return out


def spearman_rows(dataset: str, cands: Sequence[dict]) -> list[dict]:
    """Per feature, its Spearman correlation with the recorded validation return over the candidates."""
    rows = []
    for feature in FEATURES:
        pairs = [(c[feature], c["validation_return"]) for c in cands
                 if c[feature] is not None and math.isfinite(c[feature])]
        rows.append({"dataset": dataset, "feature": feature, "candidates": len(pairs),
                     "spearman": round(spearman([p[0] for p in pairs], [p[1] for p in pairs]), 3)})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", action="append", required=True, help="a study part's runs folder (repeatable)")
    parser.add_argument("--datasets", default="runs/reproduce/datasets",
                        help="the study's bag root (its --datasets; default: cq2l reproduce's)")
    parser.add_argument("--learner", default="cq2l")
    parser.add_argument("--episodes", type=int, default=20, help="validation episodes per seed for the ensemble rules")
    parser.add_argument("--other-datasets", action="store_true", help="allow parts outside the choice datasets")
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "criteria_search.csv"))
    parser.add_argument("--spearman-out", default=str(ROOT / "docs" / "results" / "criteria_spearman.csv"))
    args = parser.parse_args(argv)
    rows, spearmans = [], []
    for folder in map(Path, args.runs):
        records, grid = learner_records(folder, args.learner)
        env_id = records[0]["env_id"]
        dataset = part_name(env_id, records[0]["dataset"])
        if dataset not in CHOICE_DATASETS and not args.other_datasets:
            parser.error(f"{dataset} is not a choice dataset ({', '.join(CHOICE_DATASETS)}); see --other-datasets")
        goal = goal_threshold(env_id)
        first_row = len(rows)
        print(f"== {dataset}: {len(records)} runs", flush=True)
        cands = candidates_with_features(records, grid, Path(args.datasets))
        spearmans += spearman_rows(dataset, cands)
        chosen = feature_choices(records, grid, cands)
        for rule, per_seed in chosen.items():
            returns = {seed: c["validation_return"] for seed, c in per_seed.items()}
            rows.append(rule_row(dataset, rule, "feature-rule", EVAL_EPISODES, returns, goal))
        for rule, returns in ensemble_returns(records, chosen["fqe_final"], args.episodes).items():
            rows.append(rule_row(dataset, rule, "ensemble", args.episodes, returns, goal))
        for row in rows[first_row:]:
            print(f"  {row['kind']:12s} {row['rule']:24s} mean {row['mean_validation_return']:8.2f} "
                  f"at goal {row['at_goal']:.2f} worst {row['worst_seed_return']:7.1f}", flush=True)
    means = mean_rows(rows)
    for row in means:
        print(f"{MEAN_ROW}: {row['kind']:12s} {row['rule']:24s} {row['mean_validation_return']:8.2f} "
              f"at goal {row['at_goal']:.2f} beats fqe_final: {row['beats_fqe_final'] or '-'}")
    write_csv(Path(args.out), rows + means, COLUMNS)
    write_csv(Path(args.spearman_out), spearmans)
    print(f"wrote {args.out} and {args.spearman_out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
