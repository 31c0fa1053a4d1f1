"""The results: the finished parts as CSV tables, their summary (IQM, CIs) and the README."""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cq2l_ros.fileio import write_atomic
from cq2l_ros.study.choose import _finite
from cq2l_ros.study.figures import _learner_rank, _slug, plot_results
from cq2l_ros.study.plan import BOOTSTRAP_REPS, HEADLINE_RULE, PAPER, RULES, part_name

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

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
