"""The study's figures (matplotlib, optional)."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cq2l_ros import protocol
from cq2l_ros.study.plan import HEADLINE_RULE, LEARNERS, part_name

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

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
