"""scripts/criteria_search.py's pure helpers: the rank-sum pick and its tie-break (the same choice as
study.choose's fqe_final on one feature), the held-out features and the replace-only-if-both verdict."""

import importlib.util
import math
import os
from pathlib import Path

import numpy as np
import pytest

from cq2l_ros.study import choose

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "criteria_search.py"


@pytest.fixture(scope="module")
def cs():
    saved = dict(os.environ)  # the script sets thread variables at import; keep this process's as they were
    try:
        spec = importlib.util.spec_from_file_location("criteria_search", SCRIPT)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return module


def _final(config, order, fqe, **features):
    return {"config": config, "order": order, "updates": 100, "fqe": fqe, "path": f"{config}.json", **features}


@pytest.mark.parametrize("fqes", [(1.0, 3.0, 2.0), (3.0, 3.0, 2.0), (2.0, 3.0, 3.0), (math.nan, 1.0, 1.0),
                                  (math.nan, math.nan, math.nan)])
def test_one_feature_pick_is_study_choose_fqe_final_ties_included(cs, fqes):
    grid = ["a", "b", "c"]
    records = [{"learner": "cq2l", "seed": 0, "config": c,
                "candidates": [{"updates": 50, "path": f"{c}-early.json", "fqe": 9.0, "td": 0.0, "validation_return": 0.0},
                               {"updates": 100, "path": f"{c}.json", "fqe": f, "td": 0.0, "validation_return": 0.0}]}
               for c, f in zip(grid, fqes)]
    study_pick = next(p for p in choose(records, {"cq2l": grid}) if p["rule"] == "fqe_final")
    finals = [_final(c, i, f) for i, (c, f) in enumerate(zip(grid, fqes))]
    assert cs.rank_sum_pick(finals, ["fqe"])["path"] == study_pick["path"]


def test_rank_sum_ties_go_to_the_first_feature_then_the_earlier_configuration(cs):
    items = [_final("a", 0, 1.0, prev_agree=0.9), _final("b", 1, 3.0, prev_agree=0.1), _final("c", 2, 2.0, prev_agree=0.5)]
    assert cs.rank_sum_pick(items, ["fqe", "prev_agree"])["config"] == "b"  # every sum is 2; b ranks first in fqe
    assert cs.rank_sum_pick(items, ["prev_agree", "fqe"])["config"] == "a"
    same = [_final("a", 0, 1.0, prev_agree=0.5), _final("b", 1, 1.0, prev_agree=0.5)]
    assert cs.rank_sum_pick(same, ["fqe", "prev_agree"])["config"] == "a"
    assert cs.rank_sum_pick(items, ["fqe", "fqe", "prev_agree"])["config"] == "b"  # weights by repetition


def test_greedy_features_of_known_q_values(cs):
    q = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 2.5], [0.0, 1.0]])  # greedy 0, 1, 0, 1
    features = cs.greedy_features(q, np.array([0, 0, 0, 1]), previous=np.array([1, 1, 0, 1]))
    assert features == pytest.approx({"data_agree": 0.75, "prev_agree": 0.75, "margin": (1 + 2 + 0.5 + 1) / 4})
    assert math.isnan(cs.greedy_features(q, np.array([0, 0, 0, 1]), previous=None)["prev_agree"])


def test_a_rule_beats_fqe_final_only_on_both_return_and_share_at_goal_within_its_kind(cs):
    def row(dataset, rule, kind, ret, goal):
        return {"dataset": dataset, "rule": rule, "kind": kind, "validation_episodes": 10, "seeds": 10,
                "mean_validation_return": ret, "at_goal": goal}

    rows = [row("x", "fqe_final", "feature-rule", 100.0, 0.5), row("y", "fqe_final", "feature-rule", 200.0, 0.5),
            row("x", "higher_return", "feature-rule", 160.0, 0.5), row("y", "higher_return", "feature-rule", 160.0, 0.5),
            row("x", "both", "feature-rule", 151.0, 0.6), row("y", "both", "feature-rule", 151.0, 0.5),
            row("x", "fqe_final", "ensemble", 300.0, 0.9), row("x", "both", "ensemble", 200.0, 0.8)]
    verdict = {(r["kind"], r["rule"]): r["beats_fqe_final"] for r in cs.mean_rows(rows)}
    assert verdict == {("feature-rule", "fqe_final"): "", ("feature-rule", "higher_return"): "no",
                       ("feature-rule", "both"): "yes", ("ensemble", "fqe_final"): "", ("ensemble", "both"): "no"}
    means = {(r["kind"], r["rule"]): r["mean_validation_return"] for r in cs.mean_rows(rows)}
    assert means[("feature-rule", "fqe_final")] == 150.0
