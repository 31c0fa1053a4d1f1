"""cq2l reproduce (cq2l_ros.study): tuning and selection never read test episodes, the study
resumes, and the smoke run writes every result file.
"""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from cq2l_ros import protocol, selection, study
from cq2l_ros.data.bags import write_bag
from cq2l_ros.data.dataset import Transitions
from cq2l_ros.study import test as study_test  # the phase module whose worker the test watches


def _bag(path: Path, episodes: int = 20, length: int = 10) -> str:
    """A tiny synthetic CartPole-v0 bag: random observations and actions, reward 1 per step."""
    rng = np.random.default_rng(0)
    n = episodes * length
    obs = rng.normal(0, 0.05, size=(n, 4))
    next_obs = obs + rng.normal(0, 0.01, size=(n, 4))
    terminated = np.zeros(n, dtype=bool)
    terminated[length - 1::length] = True
    data = Transitions(obs, rng.integers(0, 2, n), np.ones(n), next_obs, terminated, np.zeros(n, dtype=bool))
    write_bag(path, data, "mcap", {"env_id": "CartPole-v0"})
    return str(path)


def _tiny_plan(bag: str) -> study.StudyPlan:
    plan = study.quick_plan(bag)
    env = replace(plan.envs[0], steps=40)
    return replace(plan, envs=(env,), seeds=(0, 1), eval_episodes=1, eval_points=2, candidates=2, test_episodes=2)


def _guard_test_split(monkeypatch: pytest.MonkeyPatch, asked: list[str]) -> None:
    """Make every request for test-split seeds raise; record the splits asked for in ``asked``."""
    real = protocol.episode_seeds

    def guarded(split: str, run_seed: int, episodes: int) -> list[int]:
        asked.append(split)
        if split == protocol.TEST:
            raise AssertionError("a tuning or selection code path read test episodes")
        return real(split, run_seed, episodes)

    monkeypatch.setattr(protocol, "episode_seeds", guarded)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory):
    """One tiny part tuned and chosen with test episodes forbidden: (plan, workdir, records,
    choices, splits asked for).
    """
    root = tmp_path_factory.mktemp("study")
    plan = _tiny_plan(_bag(root / "bag"))
    part = plan.parts()[0]
    asked: list[str] = []
    with pytest.MonkeyPatch.context() as monkeypatch:
        _guard_test_split(monkeypatch, asked)
        # FQE's budget is the study's own business; a few backups keep this test fast.
        monkeypatch.setattr(selection, "FQEConfig", partial(selection.FQEConfig, iterations=10))
        runs = study.part_runs(plan, part, part.dataset.bag)
        records = study.tune(runs, root / "work", jobs=1, log=lambda _m: None, vectorise=True)
        study.tune(runs[:1], root / "alone", jobs=1, log=lambda _m: None)  # the path of a run trained alone
        configs = {lp.name: [study.config_label(c) for c in lp.configs] for lp in plan.learners}
        choices = study.choose(records, configs)
        asked_while_choosing = list(asked)
        # The guard is live: the test phase, which must read test episodes, trips it.
        with pytest.raises(AssertionError, match="read test episodes"):
            study.test_returns(records, "CartPole-v0", 2, root / "t.json", jobs=1, log=lambda _m: None)
    return plan, root / "work", records, choices, asked_while_choosing


def test_tuning_and_selection_never_read_test_episodes(tuned) -> None:
    plan, _, records, choices, asked = tuned
    assert asked and set(asked) == {protocol.VALIDATION}
    # Every rule chose, for every learner and seed, one of that learner's own candidates.
    assert {(c["learner"], c["seed"], c["rule"]) for c in choices} == {
        (lp.name, s, r) for lp in plan.learners for s in plan.seeds for r in study.RULES}
    own = {(r["learner"], r["seed"], c["path"]) for r in records for c in r["candidates"]}
    assert all((c["learner"], c["seed"], c["path"]) in own for c in choices)


def test_choose_picks_by_each_rule() -> None:
    def record(config: str, cands: list[tuple[int, float, float, float]]) -> dict:
        return {"learner": "cq2l", "seed": 0, "config": config,
                "candidates": [{"updates": u, "path": f"{config}/{u}", "fqe": f, "td": t, "validation_return": v}
                               for u, f, t, v in cands]}

    records = [record("a", [(10, 5.0, -1.0, 100.0), (20, 1.0, -0.5, 20.0)]),
               record("b", [(10, 9.0, -2.0, 10.0), (20, float("nan"), -0.1, 50.0)])]
    chosen = {c["rule"]: c["path"] for c in study.choose(records, {"cq2l": ["a", "b"]})}
    assert chosen == {"fqe_final": "a/20", "fqe": "b/10", "td": "b/20", "oracle": "a/10", "default": "a/20"}
    records[1]["candidates"][1]["fqe"] = 6.0  # b's final now beats a's final, not b's earlier candidate
    chosen = {c["rule"]: c["path"] for c in study.choose(records, {"cq2l": ["a", "b"]})}
    assert chosen["fqe_final"] == "b/20" and chosen["fqe"] == "b/10"


def test_evaluate_batched_matches_one_episode_at_a_time() -> None:
    from cq2l_ros.evaluation import evaluate_policy

    weights = np.array([[0.0, 0.0], [0.0, 0.0], [-1.0, 1.0], [-1.0, 1.0]])

    def q_values(obs: np.ndarray) -> np.ndarray:
        return np.atleast_2d(obs) @ weights

    batched = study.evaluate_batched(q_values, "CartPole-v0", protocol.VALIDATION, 3, 4)
    single = evaluate_policy(lambda o: int(np.argmax(q_values(o)[0])), "CartPole-v0", 4, 3, protocol.VALIDATION)
    assert batched == single.returns


def test_part_resumes_tests_after_choosing_and_writes_results(tuned, tmp_path: Path) -> None:
    plan, work, records, choices, _ = tuned
    part, out = plan.parts()[0], tmp_path / "results"
    stamps = {p: p.stat().st_mtime_ns for p in work.glob("runs/**/run.json")}
    manifest = study.run_part(plan, part, work, jobs=1, log=lambda _m: None)
    # Resumed: every run.json reused, and the choices are the ones made without test episodes.
    assert {p: p.stat().st_mtime_ns for p in work.glob("runs/**/run.json")} == stamps
    assert json.loads((work / "parts" / part.name / "choices.json").read_text()) == choices
    assert manifest["runs"] == len(records) == 2 * 2 * 2 and manifest["complete"]
    study.write_results(work, out, figures=False, log=lambda _m: None, reps=50)
    with (out / "summary.csv").open() as handle:
        summary = list(csv.DictReader(handle))
    assert {(r["learner"], r["rule"]) for r in summary} == {(lp.name, r) for lp in plan.learners for r in study.RULES}
    assert all(float(r["ci_low"]) <= float(r["iqm"]) <= float(r["ci_high"]) for r in summary)
    with (out / "runs.csv").open() as handle:
        runs = list(csv.DictReader(handle))
    assert len(runs) == manifest["runs"] and all(r["fqe_test_return"] for r in runs)
    with (out / "criterion.csv").open() as handle:
        assert len(list(csv.DictReader(handle))) == sum(len(r["candidates"]) for r in records)
    readme = (out / "README.md").read_text()
    assert "| cq2l |" in readme and "184.0" in readme  # the paper's number beside ours
    assert "(No figures: not asked for (--no-figures).)" in readme and "matplotlib" not in readme
    tests = json.loads((work / "parts" / part.name / "test_returns.json").read_text())
    again = study.run_part(plan, part, work, jobs=1, log=lambda _m: None)
    assert json.loads((work / "parts" / part.name / "test_returns.json").read_text()) == tests
    assert again["wall_seconds"] >= manifest["wall_seconds"]  # the time spent before is kept, not replaced


def test_report_only_refuses_to_replace_results_by_fewer_parts(tuned, tmp_path: Path, capsys) -> None:
    plan, work, _, _, _ = tuned
    part, out = plan.parts()[0], tmp_path / "results"
    study.run_part(plan, part, work, jobs=1, log=lambda _m: None)  # finished (resumed if done before)
    out.mkdir()
    reported = [{"part": part.name}, {"part": "acrobot/dqn-s1/quantum"}]
    (out / "parts.json").write_text(json.dumps(reported))
    (out / "summary.csv").write_text("kept\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # A workdir with nothing finished: nothing to report, and the results stay.
    empty = tmp_path / "empty"
    assert study.main(["--report-only", "--workdir", str(empty), "--out", str(out), "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cq2l reproduce: error: nothing to report") and "\n" not in err
    # Fewer parts than the results report: refused, naming the part that would be lost.
    assert study.main(["--report-only", "--workdir", str(work), "--out", str(out), "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert "acrobot/dqn-s1/quantum" in err and "--replace-results" in err and "\n" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # Asked for explicitly, the results are replaced by the finished part's.
    assert study.main(["--report-only", "--workdir", str(work), "--out", str(out), "--no-figures",
                       "--replace-results"]) == 0
    assert [m["part"] for m in json.loads((out / "parts.json").read_text())] == [part.name]
    # The same parts again need no flag.
    assert study.main(["--report-only", "--workdir", str(work), "--out", str(out), "--no-figures"]) == 0


def test_a_candidate_trained_again_is_tested_again(tuned, tmp_path: Path, monkeypatch) -> None:
    # Test returns are cached by checkpoint path; a run trained again (its folder removed, or a
    # fix) writes new checkpoints at the same paths, which must not inherit the old returns.
    _, _, records, _, _ = tuned
    done = tmp_path / "test_returns.json"
    first = study.test_returns(records, "CartPole-v0", 2, done, jobs=1, log=lambda _m: None)
    paths = [c["path"] for r in records for c in r["candidates"]]
    changed, other = next((a, b) for a in paths for b in paths if Path(a).read_bytes() != Path(b).read_bytes())
    saved = Path(changed).read_bytes()
    tested: list[str] = []
    real = study._test_task
    monkeypatch.setattr(study_test, "_test_task", lambda task: (tested.append(task[0]), real(task))[1])
    try:
        Path(changed).write_bytes(Path(other).read_bytes())  # what training it again would do
        again = study.test_returns(records, "CartPole-v0", 2, done, jobs=1, log=lambda _m: None)
    finally:
        Path(changed).write_bytes(saved)
    assert tested == [changed]
    assert {p: again[p] for p in paths if p != changed} == {p: first[p] for p in paths if p != changed}
    tested.clear()
    study.test_returns(records, "CartPole-v0", 2, done, jobs=1, log=lambda _m: None)
    assert tested == [changed]  # restored: its bytes differ from the ones last tested


def test_every_learner_gets_the_same_budget() -> None:
    sizes = {lp.name: len(lp.configs) for lp in study.LEARNERS}
    assert len(set(sizes.values())) == 1, sizes
    assert len(study.SEEDS) >= 10 and study.TEST_EPISODES == 100


def test_select_parts_by_environment_or_name() -> None:
    plan = _tiny_plan("unused")
    assert [p.name for p in study.select_parts(plan, ["cartpole"])] == ["cartpole/quick/quantum"]
    assert study.select_parts(plan, ["cartpole/quick"]) == study.select_parts(plan, ["cartpole/quick/quantum"])
    full = study.StudyPlan(plan.envs)  # every learner: one part per learner group
    assert [p.name for p in full.parts()] == [f"cartpole/quick/{g}" for g in ("quantum", "classical", "single-qubit", "d3rlpy")]
    assert sorted(lp.name for p in full.parts() for lp in p.learners(full)) == sorted(lp.name for lp in study.LEARNERS)
    with pytest.raises(ValueError, match="unknown part"):
        study.select_parts(plan, ["acrobot"])


def test_only_learners_restricts_a_part_to_the_learners_named(capsys) -> None:
    plan = study.default_plan(["CartPole-v0"])
    part = study.select_parts(plan, ["cartpole/dqn-s1/quantum"])[0]
    only = study.only_learners(plan, ["cq2l"])
    runs = study.part_runs(only, part, "bag")
    assert {r.learner for r in runs} == {"cq2l"} and len(runs) == len(study.ALPHAS) * len(study.SEEDS)
    assert {r.folder for r in runs} <= {r.folder for r in study.part_runs(plan, part, "bag")}  # the same runs
    with pytest.raises(ValueError, match="unknown learner 'cq3l'"):
        study.only_learners(plan, ["cq3l"])
    assert study.main(["--list", "--part", "cartpole/dqn-s1/quantum", "--learners", "cq2l"]) == 0
    assert capsys.readouterr().out.strip() == "cartpole/dqn-s1/quantum: 30 runs of 30000 updates"
    assert study.main(["--list", "--learners", "nope"]) == 2


def test_environment_settings_make_each_learners_default_and_never_undo_a_preset() -> None:
    plan = study.default_plan(["Acrobot-v1"])  # config/acrobot.yaml: alpha 4.0, arctan encoding
    part = study.select_parts(plan, ["acrobot/dqn-s3/quantum"])[0]
    runs = study.part_runs(plan, part, "bag")
    by = {(r.learner, study.config_label(r.config)) for r in runs}
    grids = {lp.name: [study.config_label(c) for c in lp.grid(part.env.base_flags)] for lp in study.LEARNERS}
    assert grids["cq2l"][0] == "alpha-4.0" and sorted(grids["cq2l"]) == sorted(f"alpha-{a}" for a in study.ALPHAS)
    assert grids["cq2l_c"] == ["base", "encoding-linear", "lambda-init-data"]  # base is already arctan
    assert ("cq2l_c", "encoding-arctan") not in by
    flags = {r.learner: study.train_flags(r) for r in runs}
    common, own = flags["cq2l_c"]
    assert "--alpha" not in common and common[common.index("--encoding") + 1] == "arctan"  # CQ2L/C stays alpha 0
    cq2l_common = flags["cq2l"][0]
    assert cq2l_common[cq2l_common.index("--alpha") + 1] == "4.0"
    cartpole = study.default_plan(["CartPole-v0"]).envs[0]
    assert all(lp.grid(cartpole.base_flags) == lp.configs for lp in study.LEARNERS)  # finished parts keep their runs


@pytest.mark.parametrize("env_id,part_name", [("MountainCar-v0", "mountaincar/energy-s3/quantum"),
                                               ("Acrobot-v1", "acrobot/dqn-s3/quantum")])
def test_a_vectorised_group_trains_each_member_with_its_own_environment_flags(env_id: str, part_name: str) -> None:
    # A group trains with one set of common flags (its first run's): CQ2L/C and VQ-DQN in a group
    # led by CQ2L/D took the environment's alpha 4.0 and trained as CQ2L/D.
    from cq2l_ros.learners import make_config
    from cq2l_ros.sweep import Member, member_request

    plan = study.default_plan([env_id])
    part = study.select_parts(plan, [part_name])[0]
    runs = study.part_runs(plan, part, "bag")
    groups, alone = study._stack_groups(runs, 2)
    assert sum(map(len, groups)) + len(alone) == len(runs) and len(groups) >= 2
    for group in groups:
        common = study.train_flags(group[0])[0]  # what tune_group trains the whole group with
        for run in group:
            request = member_request(Member(run.folder, study.train_flags(run)[1]), ["bag"], common, Path("."))
            in_group = make_config(run.learner, **request.overrides())
            alone = member_request(Member(run.folder, study.train_flags(run)[1]), ["bag"],
                                   study.train_flags(run)[0], Path("."))
            assert in_group == make_config(run.learner, **alone.overrides()), (run.learner, run.config)
            if run.learner in ("cq2l_c", "vqdqn"):
                assert in_group.alpha == 0.0


def test_d3rlpy_peer_trains_on_the_bag_and_saves_candidates(tmp_path: Path) -> None:
    pytest.importorskip("d3rlpy", reason="d3rlpy is not installed (an optional peer: pip install -r requirements-d3rlpy.txt)")
    from cq2l_ros.data.minari_io import read_datasets
    from cq2l_ros.peers import d3rlpy_cql

    data = read_datasets([_bag(tmp_path / "bag")], 4, 2).transitions
    dataset = d3rlpy_cql.to_mdp_dataset(data, 2)
    assert len(dataset.episodes) == len(data.episode_bounds())
    seen: list[int] = []
    saved = d3rlpy_cql.train(data, 2, 0, 20, 1.0, tmp_path / "run", 10, {10, 20},
                             lambda updates, q_values: seen.append(updates))
    assert seen == [10, 20] and [u for u, _ in saved] == [10, 20]
    q_values = study.candidate_q_values(str(saved[-1][1]), 2)
    assert q_values(data.obs[:5]).shape == (5, 2)
    assert np.allclose(q_values(data.obs[:5]), d3rlpy_cql.q_values_of(_load(saved[-1][1]), 2)(data.obs[:5]))


def _load(path: Path):
    import d3rlpy

    return d3rlpy.load_learnable(str(path), device="cpu:0")


def test_refresh_fqe_rescores_only_candidates_scored_another_way(tuned, tmp_path: Path, monkeypatch) -> None:
    import shutil

    plan, work, records, _, _ = tuned
    monkeypatch.setattr(selection, "FQEConfig", partial(selection.FQEConfig, iterations=10))
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    old = json.loads(json.dumps(records))
    for cand in old[0]["candidates"]:  # as a run scored by the first-state criterion recorded it
        cand["fqe"] = -1.0
        del cand["fqe_states"]
    (copy / old[0]["folder"] / "run.json").write_text(json.dumps(old[0]))
    untouched = {r["folder"]: (copy / r["folder"] / "run.json").stat().st_mtime_ns for r in old[1:]}
    bag = plan.parts()[0].dataset.bag
    refreshed = study.refresh_fqe(old, copy, bag, "CartPole-v0", log=lambda _m: None)
    _, held_out = study._split_data(bag, "CartPole-v0")
    for cand in refreshed[0]["candidates"]:
        expected = selection.score(study.candidate_q_values(cand["path"], 2), held_out, "fqe", 0.99)
        assert cand["fqe_states"] == "all" and abs(cand["fqe"] - expected) < 1e-9
    assert json.loads((copy / old[0]["folder"] / "run.json").read_text())["candidates"] == refreshed[0]["candidates"]
    assert {r["folder"]: (copy / r["folder"] / "run.json").stat().st_mtime_ns for r in old[1:]} == untouched
    assert refreshed[1:] == records[1:]


def test_the_default_study_runs_the_ablation_on_its_ablation_datasets_and_cq2l_everywhere() -> None:
    plan = study.default_plan()
    names = {p.name: sorted(lp.name for lp in p.learners(plan)) for p in plan.parts()}
    datasets = {d.name for e in plan.envs for d in e.datasets}
    assert {n.rsplit("/", 1)[0] for n in names} == datasets  # every dataset has a part
    for dataset in datasets:
        quantum = names[f"{dataset}/quantum"]
        assert "cq2l" in quantum  # the headline learner trains on every dataset
        if dataset not in study.ABLATION:
            assert quantum == ["cq2l"] and not any(n.startswith(dataset + "/") and not n.endswith("/quantum")
                                                   for n in names)
    every = {lp.name for lp in study.LEARNERS}
    for dataset, learners in study.ABLATION.items():
        assert dataset in datasets, dataset
        ran = {lp for n, lps in names.items() if n.startswith(dataset + "/") for lp in lps}
        assert ran == set(learners or every) and ran >= {"cq2l", "cq2l_d", "cq2l_c", "vqdqn"}
    # the ablation of every learner on every environment's clean behaviour-seed and expert sets
    for env in plan.envs:
        clean = [d.name for d in env.datasets if d.name.endswith("-s3") or d.name.endswith("/expert")]
        assert len(clean) == 2 and all(c in study.ABLATION for c in clean)
        assert {lp for c in clean for n, lps in names.items() if n.startswith(c + "/") for lp in lps} == every
    assert len(plan.parts()) < len(study.default_plan(every_learner=True).parts()) == 4 * len(datasets)
    runs = {p.name: len(study.part_runs(plan, p, "")) for p in plan.parts()}
    assert runs["cartpole/dqn-s2/quantum"] == len(study.ALPHAS) * len(study.SEEDS)
    assert runs["acrobot/expert/quantum"] == 4 * 3 * len(study.SEEDS)


def test_list_names_only_the_parts_of_the_plan(capsys) -> None:
    assert study.main(["--list", "--part", "cartpole/dqn-s2"]) == 0
    assert capsys.readouterr().out.strip() == "cartpole/dqn-s2/quantum: 30 runs of 30000 updates"
    assert study.main(["--list", "--part", "cartpole/dqn-s2", "--every-learner"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 4


def test_the_plan_finds_an_environment_dataset_and_learner_by_name_or_says_which_is_missing() -> None:
    plan = study.default_plan(["Acrobot-v1"])
    assert plan.env("Acrobot-v1") is plan.envs[0]
    assert plan.dataset("Acrobot-v1", "acrobot/expert").name == "acrobot/expert"
    assert plan.learner("cq2l_c").grid_labels(plan.envs[0].base_flags)[0] == "base"
    with pytest.raises(KeyError, match="no environment 'CartPole-v0'"):
        plan.env("CartPole-v0")
    with pytest.raises(KeyError, match="no dataset 'acrobot/dqn-s9'"):
        plan.dataset("Acrobot-v1", "acrobot/dqn-s9")
    with pytest.raises(KeyError, match="no learner 'cq3l'"):
        plan.learner("cq3l")
