"""`cq2l robot-rounds` in small: the simulated robot, the recorder and policy_node as processes
over real DDS, training and the deployment gate in this process. The artefacts of every round,
and the gate's logic: a worse policy is not served, and the served one keeps collecting.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cq2l_ros import protocol
from cq2l_ros.robot import rounds
from cq2l_ros.robot.rounds import RoundsConfig, parse_explore, pd_checkpoint, plot_rounds, run_rounds


def spoiled(checkpoint):
    """``checkpoint`` with every readout scaled by 1e4: its Q-values miss every TD target by far."""
    for params in checkpoint.networks.values():
        params["nu"] = params["nu"] * 1e4
    checkpoint.metadata["spoiled"] = True
    return checkpoint


def test_two_rounds_write_their_artefacts_and_the_gate_keeps_a_worse_policy_out(tmp_path, monkeypatch):
    trained = rounds.train_policy

    def train_then_spoil(config, data, task, round_index, seed):
        checkpoint, result = trained(config, data, task, round_index, seed)
        return (spoiled(checkpoint) if round_index == 2 else checkpoint), result

    monkeypatch.setattr(rounds, "train_policy", train_then_spoil)
    out = tmp_path / "rounds"
    config = RoundsConfig(out=out, mapping=rounds.default_mapping(), rounds=2, episodes_per_round=3, test_episodes=2,
                          steps=50, rate_hz=100.0, gate_criterion="td", seed=3, seeds_per_round=2)
    records = run_rounds(config, command="test", log=lambda line: None)

    # Per round: the log, the checkpoint, the gate's decision, the test returns.
    for k in (1, 2):
        folder = out / f"round_{k}"
        assert (folder / "log" / "metadata.yaml").exists() and (folder / "checkpoint.json").exists()
        assert {"candidate_score", "served_score", "decision", "served_round"} <= set(
            json.loads((folder / "gate.json").read_text()))
        assert json.loads((folder / "test.json").read_text())["split"] == protocol.TEST
    with open(out / "rounds.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # Two policies a round, from their own seeds; the criterion picked the round's candidate.
    gate = json.loads((out / "round_1" / "gate.json").read_text())
    assert gate["seeds"] == [103, 104] and len(gate["seed_scores"]) == 2
    assert gate["candidate_score"] == max(gate["seed_scores"]) and gate["candidate_seed"] in gate["seeds"]
    assert sorted(p.name for p in (out / "round_2" / "candidates").iterdir()) == ["seed_203.json", "seed_204.json"]
    assert [r["round"] for r in rows] == ["1", "2"] and json.loads((out / "rounds.json").read_text())["command"] == "test"

    first, second = records
    # Round 1: the epsilon-random PD controller collects; the first trained policy has nothing to
    # be compared with and is served, then tested greedily on the test episodes.
    assert first.behaviour.startswith("behaviour") and first.explore == "epsilon:0.6"
    assert first.decision == "served" and first.served_score is None and first.served_round == 1
    assert first.episodes == 3 and first.test_episodes == 2 and first.log_transitions > 0
    # Round 2: the round-1 policy collects, with the default exploration...
    assert second.behaviour == "round 1 policy" and second.explore == "epsilon:0.1"
    assert f"model from file {out / 'round_1' / 'checkpoint.json'}" in (out / "round_2" / "collect_policy.log").read_text()
    # ... and the worse candidate is refused: the served policy and its test returns stay.
    assert second.decision == "refused" and second.served_round == 1
    assert second.candidate_score < second.served_score
    assert second.test_returns == first.test_returns and not (out / "round_2" / "test_robot.json").exists()
    assert 0 <= first.test_stale_fraction <= 1 and 0 < first.stepwise_test_mean <= 200
    assert (second.test_stale_fraction, second.stepwise_test_mean) == (first.test_stale_fraction,
                                                                       first.stepwise_test_mean)
    # Every log so far is trained on, each log's held-out episodes never.
    assert second.train_transitions + second.held_out_transitions == first.log_transitions + second.log_transitions
    assert plot_rounds(records, tmp_path / "rounds.png").stat().st_size > 0


def test_the_pd_behaviour_is_a_model_whose_greedy_action_is_the_pd_push():
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy

    policy = GreedyPolicy(Checkpoint.from_json(pd_checkpoint().to_json()))
    states = np.random.default_rng(0).normal(0.0, [0.5, 0.5, 0.05, 0.5], size=(500, 4))
    pushes = (states[:, 2] + 0.5 * states[:, 3] + 0.05 * states[:, 1] > 0).astype(int)
    assert np.array_equal([int(policy.act(s)) for s in states], pushes)


@pytest.mark.parametrize("text, parsed", [("none", ("none", None)), ("epsilon:0.1", ("epsilon", 0.1)),
                                          ("boltzmann:2", ("boltzmann", 2.0))])
def test_explore_flags_parse(text, parsed):
    assert parse_explore(text) == parsed


@pytest.mark.parametrize("text", ["softmax", "epsilon", "epsilon:1.5", "epsilon:x", "boltzmann:0", "none:1"])
def test_bad_explore_flags_are_one_line_errors_with_exit_code_2(text, tmp_path, capsys):
    from cq2l_ros.cli import main

    assert main(["robot-rounds", "--explore", text, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cq2l robot-rounds: error: --explore") and "\n" not in err
    assert not (tmp_path / "r").exists()  # nothing started, nothing written
