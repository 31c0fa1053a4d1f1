"""Which selection rule heads the study, chosen on validation returns only.

    python scripts/headline_rule.py --runs STUDY_WORKDIR/runs/cartpole/dqn-s1 --runs ... --learners cq2l

For every study part's runs folder given, applies each of the study's rules (``study.choose``,
the code the study runs) to the tuning records (``run.json``) and reports, per rule, the mean
and the share at the study's per-seed goal of the chosen candidates' *validation* returns (the
10 validation episodes of their curve point). No test return is read. Writes
``docs/results/headline_rule.csv``; the rule with the highest mean over every folder given heads
the study (``study.HEADLINE_RULE``); the oracle, which reads validation episodes, is out of the race.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cq2l_ros import protocol  # noqa: E402
from cq2l_ros.study import LEARNERS, RULES, choose, default_plan, part_name, write_csv  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", action="append", required=True, help="a study part's runs folder (repeatable)")
    parser.add_argument("--learners", default="cq2l")
    parser.add_argument("--label", action="append", default=[], help="a name per --runs folder (e.g. batch-16)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "results" / "headline_rule.csv"))
    args = parser.parse_args(argv)
    wanted = args.learners.split(",")
    envs = {env.env_id: env for env in default_plan().envs}
    rows, totals = [], {}
    for i, folder in enumerate(map(Path, args.runs)):
        records = [json.loads(p.read_text()) for p in sorted(folder.glob("*/*/seed-*/run.json"))]
        records = [r for r in records if r["learner"] in wanted]
        env = envs[records[0]["env_id"]]
        configs = {lp.name: lp.grid_labels(env.base_flags) for lp in LEARNERS}
        goal_iqm, per_seed, _ = protocol.GOALS[env.env_id]
        threshold = goal_iqm if per_seed is None else per_seed
        label = args.label[i] if i < len(args.label) else str(folder)
        for rule in RULES:
            values = [c["validation_return"] for c in choose(records, configs) if c["rule"] == rule]
            mean = sum(values) / len(values)
            rows.append({"runs": label, "dataset": part_name(env.env_id, records[0]["dataset"]), "rule": rule,
                         "seeds": len(values), "mean_validation_return": round(mean, 2),
                         "at_goal": round(sum(v >= threshold for v in values) / len(values), 2)})
            if rule != "oracle":
                totals[rule] = totals.get(rule, 0.0) + mean / len(args.runs)
            print(" ".join(f"{k}={v}" for k, v in rows[-1].items()))
    for rule, mean in sorted(totals.items(), key=lambda kv: -kv[1]):
        rows.append({"runs": "all", "dataset": "mean over the folders", "rule": rule, "seeds": "",
                     "mean_validation_return": round(mean, 2), "at_goal": ""})
        print(f"over all: {rule} {mean:.1f}")
    write_csv(Path(args.out), rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
