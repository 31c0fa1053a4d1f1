"""The protocol: disjoint seed ranges, tuning paths that never read test episodes, statistics."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cq2l_ros import protocol
from cq2l_ros.protocol import MAX_EPISODES, MAX_RUN_SEEDS, TEST, VALIDATION

run_seeds = st.integers(0, MAX_RUN_SEEDS - 1)
counts = st.integers(1, MAX_EPISODES)


@given(run_seeds, counts, run_seeds, counts)
def test_validation_and_test_seeds_never_meet_nor_meet_collection(r1, n1, r2, n2):
    validation = protocol.episode_seeds(VALIDATION, r1, n1)
    test = protocol.episode_seeds(TEST, r2, n2)
    assert not set(validation) & set(test)
    for seeds in (validation, test):
        assert min(seeds) >= protocol.COLLECTION_END  # above every data-collection seed
        assert max(seeds) < 2**32


@given(st.sampled_from(protocol.SPLITS), run_seeds, counts, run_seeds, counts)
def test_two_runs_share_no_episode_whatever_their_episode_counts(split, r1, n1, r2, n2):
    a, b = protocol.episode_seeds(split, r1, n1), protocol.episode_seeds(split, r2, n2)
    if r1 == r2:
        assert a[: min(n1, n2)] == b[: min(n1, n2)]  # more episodes of one run extend it
    else:
        assert not set(a) & set(b)


def test_the_issue_overlap_is_gone():
    # Before: seed 0 with 100 episodes covered the 10-episode blocks of seeds 0-9.
    long_run = set(protocol.episode_seeds(VALIDATION, 0, 100))
    for seed in range(1, 10):
        assert not long_run & set(protocol.episode_seeds(VALIDATION, seed, 10))


def test_bounds_are_enforced():
    with pytest.raises(ValueError, match="episodes"):
        protocol.episode_seeds(TEST, 0, MAX_EPISODES + 1)
    with pytest.raises(ValueError, match="run seed"):
        protocol.episode_seeds(TEST, MAX_RUN_SEEDS, 1)
    with pytest.raises(ValueError, match="split"):
        protocol.episode_seeds("train", 0, 1)
    with pytest.raises(ValueError):
        protocol.check_collection_seed(protocol.COLLECTION_END)
    assert protocol.episode_seed(TEST, 3, 7) == protocol.episode_seeds(TEST, 3, 8)[7]


def test_evaluation_plays_the_episodes_the_protocol_names(monkeypatch):
    from cq2l_ros import evaluation

    reset_seeds = []

    class Env:
        def reset(self, seed):
            reset_seeds.append(seed)
            return np.zeros(4), {}

        def step(self, action):
            return np.zeros(4), 1.0, True, False, {}

        def close(self):
            pass

    monkeypatch.setattr(evaluation, "make_env", lambda env_id: Env())
    evaluation.evaluate_policy(lambda o: 0, "CartPole-v0", 3, seed=5, split=TEST)
    assert reset_seeds == protocol.episode_seeds(TEST, 5, 3)


@pytest.fixture
def splits_read(monkeypatch):
    """Every split any evaluation asks the protocol for, in order."""
    asked = []
    real = protocol.episode_seeds

    def watched(split, run_seed, episodes):
        asked.append(split)
        return real(split, run_seed, episodes)

    monkeypatch.setattr(protocol, "episode_seeds", watched)
    return asked


def _tiny_dataset():
    from cq2l_ros.behavior import collect_dataset

    return collect_dataset("CartPole-v0", 200, "random", seed=1)[0]


def test_training_and_selection_never_read_test_episodes(splits_read):
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.selection import FQEConfig, select_checkpoint
    from cq2l_ros.training import train_offline

    data, held_out = protocol.holdout_split(_tiny_dataset(), 0.3)
    learner = Learner(make_config("cql_mlp"))  # any learner: the loop is the same, the MLP is fast
    result = train_offline(learner, data, 30, eval_every=10, eval_episodes=1, candidate_every=10)
    for criterion in ("td", "fqe"):
        select_checkpoint(result.candidates, held_out, criterion, 0.99, FQEConfig(iterations=2, steps_per_iteration=2))
    assert splits_read and set(splits_read) == {VALIDATION}
    # The watch works: a report reads the test split through the same function.
    from cq2l_ros.evaluation import evaluate_policy

    evaluate_policy(learner.act, "CartPole-v0", 1, split=TEST)
    assert splits_read[-1] == TEST


def test_cli_train_with_selection_never_reads_test_episodes(splits_read, tmp_path):
    from cq2l_ros.cli import main
    from cq2l_ros.data.bags import write_bag

    bag = write_bag(tmp_path / "bag", _tiny_dataset(), "mcap", {"env_id": "CartPole-v0"})
    assert main(["train", str(bag), "--steps", "20", "--eval-every", "10", "--eval-episodes", "1", "--learner", "cql_mlp",
                 "--checkpoint-every", "10", "--select", "td", "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert splits_read and set(splits_read) == {VALIDATION}


def test_holdout_is_fixed_by_the_protocol_and_disjoint_from_training():
    data = _tiny_dataset()
    train, held = protocol.holdout_split(data, 0.25)
    again_train, again_held = protocol.holdout_split(data, 0.25)
    assert len(train) + len(held) == len(data)
    assert np.array_equal(held.obs, again_held.obs) and np.array_equal(train.obs, again_train.obs)
    n = len(data.episode_bounds())
    assert len(held.episode_bounds()) == max(1, round(0.25 * n))
    rows = {tuple(r) for r in train.to_rows(np.float64)}
    assert not any(tuple(r) in rows for r in held.to_rows(np.float64))
    with pytest.raises(ValueError, match="at least 2 episodes"):
        protocol.holdout_episodes(1)


def test_fraction_solved_uses_the_task_threshold():
    assert protocol.fraction_solved([200, 195, 150, 194.9], "CartPole-v0") == 0.5
    assert protocol.fraction_reaching([200, 190, 85.4], 190) == pytest.approx(2 / 3)


def test_interval_estimates_by_rliable():
    pytest.importorskip("rliable", reason="the study's statistics need rliable (pip install -r requirements-study.txt)")
    # The issue's ten CartPole finals: the IQM it quotes, and a CI around it.
    finals = np.array([170.8, 200, 200, 85.4, 141.9, 200, 199.3, 198.3, 145.7, 151.4])
    estimate = protocol.interval_estimates(finals, reps=500)
    assert estimate["iqm"] == pytest.approx(177.58, abs=0.01)
    assert estimate["ci_low"] < estimate["iqm"] < estimate["ci_high"] <= 200
    state = np.random.get_state()[1].copy()
    assert protocol.interval_estimates(finals, reps=500) == estimate  # seeded: reproducible
    assert np.array_equal(np.random.get_state()[1], state)  # and the global generator left as it was


def test_cli_evaluate_plays_the_split_it_is_asked_for(splits_read, tmp_path, capsys):
    import json

    from cq2l_ros.cli import main
    from cq2l_ros.learners import Learner, make_config

    ckpt = Learner(make_config("cql_mlp")).checkpoint().save(tmp_path / "m.json")
    assert main(["evaluate", str(ckpt), "--episodes", "2", "--json"]) == 0
    default = json.loads(capsys.readouterr().out)
    assert main(["evaluate", str(ckpt), "--episodes", "2", "--split", "test", "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)
    assert splits_read == [VALIDATION, TEST]  # validation unless test is asked for
    assert default["split"] == VALIDATION and reported["split"] == TEST
    assert main(["evaluate", str(ckpt), "--episodes", str(MAX_EPISODES + 1), "--split", "test"]) == 2
    assert "episodes must be in" in capsys.readouterr().err


def test_goal_check_counts_seeds_at_the_goal_and_needs_both_parts() -> None:
    nine = np.array([200.0] * 9 + [150.0])
    assert protocol.goal_check(nine, 200.0, "CartPole-v0") == (0.9, True)
    eight = np.array([200.0] * 8 + [189.9, 150.0])  # IQM is high, but two seeds miss 190
    assert protocol.goal_check(eight, 199.0, "CartPole-v0") == (0.8, False)
    assert protocol.goal_check(nine, 194.9, "CartPole-v0") == (0.9, False)  # the IQM part
    acrobot = np.array([-85.0, -88.0, -95.0])
    assert protocol.goal_check(acrobot, -88.0, "Acrobot-v1") == (2 / 3, True)
    assert protocol.goal_check(acrobot, -91.0, "Acrobot-v1")[1] is False
    assert protocol.goal_check(nine, 1.0, "my-robot") == (None, None)
