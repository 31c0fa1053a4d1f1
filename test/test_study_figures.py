"""The study's figures (cq2l_ros.study.plot_results) from summary rows alone: each dataset's
IQM panel lists only the learners that ran there, the ablation compares learners per
environment on its own axis, and every figure fits the README's width.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from cq2l_ros import protocol, study

pytest.importorskip("matplotlib")

#: (environment, dataset, learners that ran there): 13 datasets, as in the study.
PARTS = (
    *(("CartPole-v0", f"cartpole/{d}", ("cq2l",)) for d in ("dqn-s1", "dqn-s2", "random")),
    ("CartPole-v0", "cartpole/dqn-s3", tuple(lp.name for lp in study.LEARNERS)),
    ("CartPole-v0", "cartpole/expert", ("cq2l", "vqdqn", "bc")),
    ("Acrobot-v1", "acrobot/dqn-s1", ("cq2l", "cq2l_d")),
    *(("Acrobot-v1", f"acrobot/{d}", ("cq2l",)) for d in ("dqn-s2", "dqn-s3", "expert")),
    *(("MountainCar-v0", f"mountaincar/{d}", ("cq2l",)) for d in ("energy-s1", "energy-s2", "energy-s3", "expert")),
)
_LEVEL = {"CartPole-v0": 180.0, "Acrobot-v1": -90.0, "MountainCar-v0": -125.0}


def _rows(parts=PARTS) -> dict[str, list[dict]]:
    """Summary, criterion and correlation rows of ``parts`` as ``collect_rows`` gives them (no runs)."""
    summary, criterion, correlation = [], [], []
    for env_id, dataset, learners in parts:
        level = _LEVEL[env_id]
        for i, learner in enumerate(learners):
            for rule in study.RULES:
                summary.append({"env_id": env_id, "dataset": dataset, "learner": learner, "rule": rule, "seeds": 3,
                                "iqm": level - i, "ci_low": level - i - 10, "ci_high": level - i + 5,
                                "paper": study.PAPER.get((env_id, learner)) if rule == study.HEADLINE_RULE else None})
            criterion += [{"env_id": env_id, "dataset": dataset, "learner": learner, "config": "a", "seed": s,
                           "updates": 10, "fqe": float(s), "td": -float(s), "test_return": level + s} for s in range(3)]
        correlation += [{"env_id": env_id, "dataset": dataset, "learner": "all", "criterion": c,
                         "candidates": 3, "spearman": 0.5} for c in ("fqe", "td", "validation_return")]
    return {"runs": [], "selections": [], "summary": summary, "criterion": criterion, "correlation": correlation}


def _png_size(path: Path) -> tuple[int, int]:
    width, height = struct.unpack(">II", path.read_bytes()[16:24])  # the IHDR chunk
    return width, height


def test_iqm_panels_list_only_the_learners_that_ran_there() -> None:
    from cq2l_ros.plotting import pyplot

    fig = study.iqm_figure(_rows()["summary"])
    try:
        panels = {ax.get_gid(): ax for ax in fig.get_axes() if ax.get_gid()}  # gid: the panel's dataset
        ticks = {dataset: [t.get_text() for t in ax.get_yticklabels()] for dataset, ax in panels.items()}
        expected = {dataset: [lp.name for lp in study.LEARNERS if lp.name in learners][::-1]  # top to bottom
                    for _, dataset, learners in PARTS}
        assert ticks == expected
        assert ticks["cartpole/dqn-s2"] == ["cq2l"] and panels["cartpole/dqn-s2"].get_title(loc="left") == "dqn-s2"
        # Every panel of an environment draws its goal.
        for env_id, dataset, _ in PARTS:
            goal = protocol.GOALS[env_id][0]
            assert any(list(line.get_xdata()) == [goal, goal] for line in panels[dataset].get_lines()), dataset
    finally:
        pyplot().close(fig)


def test_ablation_has_a_panel_per_environment_with_a_comparison() -> None:
    from cq2l_ros.plotting import pyplot

    fig = study.ablation_figure(_rows()["summary"])
    try:
        axes = [ax for ax in fig.get_axes() if ax.get_visible()]
        assert [ax.get_title().split(":")[0] for ax in axes] == ["CartPole-v0", "Acrobot-v1"]  # no MountainCar
        cartpole, acrobot = axes
        assert [t.get_text() for t in cartpole.get_xticklabels()] == [lp.name for lp in study.LEARNERS]
        assert [t.get_text() for t in acrobot.get_xticklabels()] == ["cq2l", "cq2l_d"]
        # Own y-axes: CartPole's 0..200 scale is not Acrobot's.
        assert cartpole.get_ylim()[0] > 0 > acrobot.get_ylim()[1]
        labels = cartpole.get_legend_handles_labels()[1]
        assert {"dqn-s3", "expert"} <= set(labels) and "dqn-s1" not in labels  # datasets with one learner left out
        assert any(label.startswith("paper") for label in labels) and any(label.startswith("goal") for label in labels)
    finally:
        pyplot().close(fig)
    assert study.ablation_figure(_rows(PARTS[:3])["summary"]) is None  # nothing to compare


def test_plot_results_fits_the_readme_and_skips_an_empty_ablation(tmp_path: Path) -> None:
    made = study.plot_results(tmp_path, tmp_path, _rows())
    assert {"iqm.png", "ablation.png", "criterion_scatter.png"} <= set(made)
    for name in made:
        width, height = _png_size(tmp_path / name)
        assert 600 <= width <= 900 and height <= 1000, (name, width, height)
    alone = tmp_path / "alone"
    alone.mkdir()
    assert "ablation.png" not in study.plot_results(alone, alone, _rows(PARTS[:3]))
