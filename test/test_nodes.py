"""Each node's behaviour in-process, with real rclpy on Fast DDS (a private context per test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rosutil import Graph, params
from std_msgs.msg import Float32MultiArray, Int32, String
from test_bags import make_transitions

from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
from cq2l_ros.data.bags import read_bag, write_bag
from cq2l_ros.data.codec import serialize_float32_multiarray_cdr
from cq2l_ros.learners import Learner, make_config
from cq2l_ros.nodes.common import IO_QOS, MODEL_QOS, TRANSITIONS_QOS, float_array_msg


def model_json(seed=0, updates=0):
    learner = Learner(make_config("cq2l", seed=seed))
    return learner.checkpoint({"updates": updates}, include_training_state=False).to_json(include_training_state=False)


class Client:
    """Publishes observations and collects answers."""

    def __init__(self, graph: Graph) -> None:
        self.node = graph.node("client")
        self.obs_pub = self.node.create_publisher(Float32MultiArray, "observation", IO_QOS)
        self.model_pub = self.node.create_publisher(String, "cq2l/policy_model", MODEL_QOS)
        self.actions, self.q_values = [], []
        self.node.create_subscription(Int32, "action", lambda m: self.actions.append(m.data), IO_QOS)
        self.node.create_subscription(Float32MultiArray, "q_values", lambda m: self.q_values.append(list(m.data)), IO_QOS)

    def send(self, values) -> None:
        self.obs_pub.publish(float_array_msg(values, "observation"))


def test_policy_answers_valid_and_ignores_invalid_observations(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=str(ckpt))))
    client = Client(graph)
    assert graph.spin_until(lambda: node.count_subscribers("action") > 0 and client.obs_pub.get_subscription_count() > 0)
    reference = GreedyPolicy(Checkpoint.load(ckpt))
    good = [[0.01, 0.2, -0.03, 0.1], [0.5, -1.0, 0.1, 0.4], [-0.2, 0.0, 0.05, -0.3]]
    bad_raw = [b"\x00\x01\x00\x00\x05", b"\x07", serialize_float32_multiarray_cdr(np.zeros((1, 12)))[:-3]]
    for obs in good:
        client.send([1.0, 2.0])  # wrong length
        client.send([float("nan")] * 4)
        client.send([])
        client.obs_pub.publish(bad_raw[len(client.actions) % 3])
        client.send(obs)
        answered = len(client.actions)
        graph.spin_until(lambda n=answered: len(client.actions) > n, 5)
    assert graph.spin_until(lambda: len(client.q_values) == 3)
    graph.spin_for(0.3)
    assert client.actions == [int(reference.act(np.array(o, np.float32).astype(float))) for o in good]
    np.testing.assert_allclose(client.q_values, [reference.q_values(np.array(o, np.float32).astype(float)) for o in good],
                               rtol=1e-5)
    assert node.rejected["wrong_length"] == 3 and node.rejected["non_finite"] == 3 and node.rejected["empty"] == 3
    assert node.rejected["malformed"] == 3
    assert node.answered == 3


def test_policy_waits_for_a_model_then_swaps_and_rejects_bad_ones(graph):
    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context))
    client = Client(graph)
    obs = [0.05, 0.1, -0.02, 0.2]
    assert graph.spin_until(lambda: client.obs_pub.get_subscription_count() > 0)
    client.send(obs)
    assert graph.spin_until(lambda: node.rejected["no_model"] == 1)
    assert client.actions == []
    client.model_pub.publish(String(data=model_json(seed=1, updates=10)))
    assert graph.spin_until(lambda: node.models_loaded == 1)
    first = node.policy
    for bad in ("{not json", json.dumps({"format": "cq2l_ros.checkpoint", "version": 1}), "[" * 100_000):
        client.model_pub.publish(String(data=bad))
        graph.spin_until(lambda: False, 0.2)
    assert graph.spin_until(lambda: node.models_rejected == 3)
    assert node.policy is first  # the old model is kept
    client.send(obs)
    assert graph.spin_until(lambda: len(client.q_values) == 1)
    client.model_pub.publish(String(data=model_json(seed=2, updates=20)))
    assert graph.spin_until(lambda: node.models_loaded == 2)
    client.send(obs)
    assert graph.spin_until(lambda: len(client.q_values) == 2)
    assert client.q_values[0] != client.q_values[1]
    assert node.model_info["updates"] == 20


def test_policy_finite_shots_estimate_the_exact_q_values(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=str(ckpt), shots=20000)))
    client = Client(graph)
    assert graph.spin_until(lambda: client.obs_pub.get_subscription_count() > 0)
    obs = [0.3, -0.1, 0.2, 0.5]
    for _ in range(2):
        client.send(obs)
    assert graph.spin_until(lambda: len(client.q_values) == 2)
    exact = GreedyPolicy(Checkpoint.load(ckpt)).q_values(np.array(obs, np.float32).astype(float))
    assert client.q_values[0] != client.q_values[1]  # sampled, so each readout differs
    np.testing.assert_allclose(client.q_values[0], exact, atol=0.05)
    assert node.shots == 20000


def test_trainer_learns_from_bag_and_topic_publishes_and_resumes(graph, tmp_path):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(200), rows_per_message=10)
    ckpt_dir = tmp_path / "ckpt"
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=250, max_updates=300, publish_every=100, checkpoint_every=100,
        checkpoint_dir=str(ckpt_dir), deploy_gate=False)))  # every row trained on, every model published
    assert trainer.bag_rows == 200
    feeder = graph.node("feeder")
    pub = feeder.create_publisher(Float32MultiArray, "cq2l/transitions", TRANSITIONS_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0)
    graph.spin_for(0.3)
    assert trainer.learner.updates == 0  # 200 < min_transitions: waiting for live data
    rows = make_transitions(100, seed=3).to_rows()
    pub.publish(serialize_float32_multiarray_cdr(rows[:60]))
    for i in range(60, 100):
        pub.publish(serialize_float32_multiarray_cdr(rows[i : i + 1]))
    bad = rows[:2].copy()
    bad[0, 0] = np.inf
    pub.publish(serialize_float32_multiarray_cdr(bad))
    pub.publish(serialize_float32_multiarray_cdr(np.zeros((1, 10))))  # width for obs_dim 3
    pub.publish(b"\x00\x01\x00\x00garbage")
    assert graph.spin_until(lambda: trainer.finished and trainer.messages_received == 44, 30)
    assert trainer.rows_received == 100 and trainer.rejected == 3
    assert len(trainer.dataset) == 300
    assert trainer.learner.updates == 300
    # A subscriber that comes late still gets the model (transient_local).
    models = []
    late = graph.node("late")
    late.create_subscription(String, "cq2l/policy_model", lambda m: models.append(m.data), MODEL_QOS)
    assert graph.spin_until(lambda: models)
    assert Checkpoint.from_json(models[-1]).metadata["updates"] == 300
    saved = Checkpoint.load(ckpt_dir / "checkpoint.json")
    assert saved.metadata["updates"] == 300 and saved.training_state is not None
    # Resume: a new trainer continues from the checkpoint, Adam state included.
    resumed = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, max_updates=350, checkpoint_dir=str(ckpt_dir), resume=True)))
    assert resumed.learner.updates == 300
    assert resumed.learner.optimizers["A"].t == trainer.learner.optimizers["A"].t
    assert graph.spin_until(lambda: resumed.finished, 30)
    assert Checkpoint.load(ckpt_dir / "checkpoint.json").metadata["updates"] == 350


def test_trainer_deployment_gate_refuses_a_worse_model_and_publishes_a_not_worse_one(graph, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(200))  # 20 episodes
    common = {"bags": [str(bag)], "subscribe": False, "min_transitions": 10**6,  # no training: models set by hand
              "deploy_gate": True, "gate_criterion": "td"}
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(**common,
                                                                                       diagnostics_period=0.1)))
    assert len(trainer.held_out) == 20 and len(trainer.dataset) == 180  # the protocol's 2 held-out episodes
    models, reports = [], []
    listener = graph.node("listener")
    listener.create_subscription(String, "cq2l/policy_model", lambda m: models.append(m.data), MODEL_QOS)
    listener.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        {kv.key: kv.value for kv in s.values} for s in m.status if "trainer" in s.name), 10)
    assert trainer.publish_model()  # nothing served yet
    assert graph.spin_until(lambda: len(models) == 1)
    nets = trainer.learner.networks
    nu = {name: q.params["nu"].copy() for name, q in nets.items()}
    for q in nets.values():
        q.params["nu"] *= 50.0  # Q-values far off the held-out returns: a far larger TD error
    assert not trainer.publish_model()
    for name, q in nets.items():
        q.params["nu"][...] = nu[name]  # the served model again: not worse, published
    assert trainer.publish_model()
    assert graph.spin_until(lambda: len(models) == 2)
    assert graph.spin_until(lambda: reports and reports[-1].get("gate_refusals") == "1", 5)
    graph.spin_for(0.2)
    assert len(models) == 2
    # deploy_gate false: every model goes out, and no data is held out.
    ungated = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(**{**common, "deploy_gate": False})))
    assert len(ungated.held_out) == 0 and len(ungated.dataset) == 200
    for q in ungated.learner.networks.values():
        q.params["nu"] *= 50.0
    assert ungated.publish_model() and ungated.publish_model()


def test_trainer_rejects_a_bad_bag_at_start(graph, tmp_path):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(50))
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:300])
    with pytest.raises(ValueError, match="parameter bags: .*bag"):
        TrainerNode(context=graph.context, parameter_overrides=params(bags=[str(bag)]))
    with pytest.raises(ValueError, match="unknown environment"):
        TrainerNode(context=graph.context, parameter_overrides=params(env_id="Pong-v5"))


def test_bridge_evaluates_through_the_policy_and_publishes_transitions(graph, tmp_path):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=str(ckpt))))
    rows = []
    listener = graph.node("listener")
    listener.create_subscription(Float32MultiArray, "cq2l/transitions", lambda m: rows.append(list(m.data)),
                                 TRANSITIONS_QOS)
    summary_file = tmp_path / "summary.json"
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        episodes=2, timeout=0.5, summary_file=str(summary_file))))
    assert graph.spin_until(lambda: bridge.done.done(), 60)
    graph.spin_for(0.3)
    summary = json.loads(summary_file.read_text())
    assert summary["episodes"] == 2 and summary["missing_answers"] == 0
    assert summary["answers"] == summary["steps"] == len(rows)
    # The same episodes played directly with the policy give the same returns.
    from cq2l_ros.evaluation import evaluate_policy

    policy = GreedyPolicy(Checkpoint.load(ckpt))
    direct = evaluate_policy(lambda o: int(policy.act(o.astype(np.float32).astype(float))), "CartPole-v0", 2, 0)
    assert summary["returns"] == direct.returns
    assert summary["latency_p50_ms"] > 0


def test_bridge_reports_a_missing_policy(graph):
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        episodes=1, timeout=0.1, startup_timeout=0.5)))
    assert graph.spin_until(lambda: bridge.done.done(), 10)
    assert bridge.exit_code == 1 and bridge.summary()["episodes"] == 0


def test_record_play_train_round_trip(graph, tmp_path):
    from cq2l_ros.nodes.bag_player_node import BagPlayerNode
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode
    from cq2l_ros.nodes.trainer_node import TrainerNode

    out = tmp_path / "recorded"
    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(
        output=str(out), storage="sqlite3")))
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(mode="random", episodes=5)))
    assert graph.spin_until(lambda: bridge.done.done(), 30)
    steps = bridge.steps
    assert graph.spin_until(lambda: recorder.writer is not None and recorder.writer.rows == steps, 10)
    recorder.on_shutdown()
    contents = read_bag(out, 4, 2)
    assert len(contents.transitions) == steps and contents.storage == "sqlite3"
    assert len(contents.transitions.episode_bounds()) == 5
    # Play it (as fast as the trainer takes it) into a trainer.
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        min_transitions=steps, max_updates=50, deploy_gate=False)))  # no rows held out
    player = graph.add(BagPlayerNode(context=graph.context, parameter_overrides=params(bag=str(out), chunk=7)))
    assert graph.spin_until(lambda: player.done.done(), 30)
    assert graph.spin_until(lambda: trainer.finished, 30)
    assert trainer.rows_received == steps and trainer.rejected == 0
    np.testing.assert_array_equal(trainer.dataset.transitions().to_rows(), contents.transitions.to_rows())


def test_player_refuses_a_corrupt_bag(graph, tmp_path):
    from cq2l_ros.nodes.bag_player_node import BagPlayerNode

    bag = write_bag(tmp_path / "bag", make_transitions(500))
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-2000])
    with pytest.raises(ValueError, match="bag"):
        BagPlayerNode(context=graph.context, parameter_overrides=params(bag=str(bag)))


def test_trainer_resume_replans_the_schedule_and_applies_changed_parameters(graph, tmp_path):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(100), rows_per_message=10)
    ckpt_dir = tmp_path / "ckpt"
    common = {"bags": [str(bag)], "min_transitions": 1, "subscribe": False, "checkpoint_dir": str(ckpt_dir)}
    first = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(**common, max_updates=40)))
    assert graph.spin_until(lambda: first.finished, 30)
    at_40 = Checkpoint.load(ckpt_dir / "checkpoint.json")
    resumed = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        **common, max_updates=60, resume=True, alpha=1.0)))
    assert resumed.learner.updates == 40 and resumed.learner.config.alpha == 1.0
    assert resumed.changed_on_resume == ["alpha 0.25 -> 1.0", "schedule_steps 40 -> 60"]
    assert resumed.get_parameter("learner").value == "cq2l"  # the checkpoint's learner
    assert graph.spin_until(lambda: resumed.finished, 30)
    at_60 = Checkpoint.load(ckpt_dir / "checkpoint.json")
    assert at_60.metadata["updates"] == 60 and at_60.training_state["config"]["alpha"] == 1.0
    for name, values in at_40.networks.items():
        assert any(np.max(np.abs(at_60.networks[name][k] - v)) > 1e-6 for k, v in values.items()), name
    with pytest.raises(ValueError, match="cannot change encoding on resume"):
        TrainerNode(context=graph.context, parameter_overrides=params(**common, resume=True, encoding="arctan"))
    with pytest.raises(ValueError, match="trained as cq2l, not cq2l_d"):
        TrainerNode(context=graph.context, parameter_overrides=params(**common, resume=True, learner="cq2l_d"))


def test_trainer_survives_checkpoint_write_failures_and_keeps_the_last_good_one(graph, tmp_path, monkeypatch):
    import errno
    import os

    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(100), rows_per_message=10)
    ckpt_dir = tmp_path / "ckpt"
    good = Learner(make_config("cq2l", seed=9)).checkpoint().save(ckpt_dir / "checkpoint.json")
    good_bytes = good.read_bytes()
    stale = ckpt_dir / ".checkpoint.json.k3j2h1ab.tmp"  # left by a writer killed mid-write
    stale.write_text('{"format": "cq2l_ros.check')

    def disk_full(_fd):  # root ignores permissions, so fail the write itself
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, subscribe=False, max_updates=200, checkpoint_every=100,
        checkpoint_dir=str(ckpt_dir), diagnostics_period=0.1)))
    assert not stale.exists()
    reports = []
    listener = graph.node("diag_listener")
    listener.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        {kv.key: kv.value for kv in s.values} for s in m.status if "trainer" in s.name), 10)
    assert graph.spin_until(lambda: trainer.finished, 30)
    assert trainer.learner.updates == 200 and trainer.checkpoint_write_failures == 2  # at 100 and 200
    assert graph.spin_until(lambda: reports and reports[-1].get("checkpoint_write_failures") == "2", 5)
    assert good.read_bytes() == good_bytes  # the last good checkpoint is intact
    assert sorted(p.name for p in ckpt_dir.iterdir()) == ["checkpoint.json"]  # no temporary left
    monkeypatch.undo()  # space again: the next write succeeds
    assert trainer.save_checkpoint() and Checkpoint.load(good).metadata["updates"] == 200


def test_a_wrong_typed_parameter_is_a_one_line_error_with_exit_2(graph, tmp_path):
    import subprocess
    import sys

    from cq2l_ros.nodes.trainer_node import TrainerNode

    result = subprocess.run([sys.executable, "-m", "cq2l_ros.nodes.trainer_node", "--ros-args", "-p", "bags:=run.mcap"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == "error: parameter bags: must be a list of strings (e.g. ['a', 'b']), got 'run.mcap' " \
        "(a string)"
    for values, reason in (({"seed": "abc"}, "parameter seed: must be an integer, got 'abc'"),
                           ({"batch_size": 0}, "parameter batch_size: must be >= 1 and <= 4096, got 0"),
                           ({"gamma": 1}, "parameter gamma: must be a floating-point number")):
        with pytest.raises(ValueError, match=reason.replace("(", r"\(")):
            TrainerNode(context=graph.context, parameter_overrides=params(**values))


# ---- the policy's inference is guarded: non-finite Q-values and callback errors -------------


def _scaled_model_json(seed, **scale):
    """A valid-looking model whose parameters ``scale`` name are set to a huge value."""
    ckpt = Learner(make_config("cq2l", seed=seed)).checkpoint({"updates": seed}, include_training_state=False)
    for network in ckpt.networks.values():
        for name, value in scale.items():
            network[name][:] = value
    return ckpt.to_json(include_training_state=False)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("shots", [0, 50])
@pytest.mark.parametrize("huge", [{"lam": 1e308}, {"nu": 1.7e308}])
def test_policy_gives_no_answer_for_non_finite_q_values(graph, shots, huge):
    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.nodes.policy_node import PolicyNode

    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(shots=shots, diagnostics_period=0.1)))
    client = Client(graph)
    reports = []
    client.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        {kv.key: kv.value for kv in s.values} for s in m.status if "policy" in s.name), 10)
    assert graph.spin_until(lambda: client.obs_pub.get_subscription_count() > 0 and node.count_subscribers("action") > 0)
    client.model_pub.publish(String(data=_scaled_model_json(1, **huge)))
    assert graph.spin_until(lambda: node.models_loaded == 1)
    big = [2.0, 2.0, 2.0, 2.0]  # lam * s overflows; nu * <O> does not fit a float32
    for _ in range(3):
        client.send(big)
    assert graph.spin_until(lambda: getattr(node, "nonfinite_q", 0) + node.answered >= 3)
    assert node.answered == 0 and node.nonfinite_q == 3
    assert graph.spin_until(lambda: reports and reports[-1].get("nonfinite_q") == "3", 5)
    # The node is alive and serves the next valid model.
    client.model_pub.publish(String(data=model_json(seed=2, updates=7)))
    assert graph.spin_until(lambda: node.models_loaded == 2)
    client.send(big)
    assert graph.spin_until(lambda: len(client.q_values) == 1)
    assert client.actions == [int(np.argmax(client.q_values[0]))] and all(np.isfinite(client.q_values[0]))
    assert node.answered == 1 and node.nonfinite_q == 3 and node.callback_errors == 0


def test_policy_callbacks_survive_unexpected_exceptions(graph, tmp_path):
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=str(ckpt))))
    client = Client(graph)
    assert graph.spin_until(lambda: client.obs_pub.get_subscription_count() > 0 and node.count_subscribers("action") > 0)
    served = node.policy

    class Broken:
        obs_dim = 4

        def q_values(self, *_args):
            raise RuntimeError("a bug in the model code")

    node.policy = Broken()
    client.send([0.1, 0.2, 0.3, 0.4])
    assert graph.spin_until(lambda: getattr(node, "callback_errors", 0) == 1)
    node.policy = served
    client.send([0.1, 0.2, 0.3, 0.4])
    assert graph.spin_until(lambda: len(client.actions) == 1)
    assert node.answered == 1 and node.callback_errors == 1


def _run_node(fail_at):
    """``common.run`` of a node that raises a ValueError at start-up or in a callback."""
    import contextlib
    import io

    from rclpy.node import Node

    from cq2l_ros.nodes.common import run

    class Failing(Node):
        def __init__(self) -> None:
            super().__init__("failing_node")
            if fail_at == "start":
                raise ValueError("parameter x: bad")
            self.create_timer(0.01, self.tick)

        def tick(self) -> None:
            raise ValueError("a run-time value error")

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = run(Failing, ["failing_node"])
    return code, err.getvalue()


def test_run_reports_only_construction_errors_as_start_up_errors():
    code, err = _run_node("start")
    assert code == 2 and err.strip() == "error: parameter x: bad"
    code, err = _run_node("spin")
    assert code == 1
    assert "run time" in err and "a run-time value error" in err and "Traceback" in err


def test_trainer_exits_when_done_or_keeps_serving_its_last_model(tmp_path):
    """exit_when_done: the process ends (code 0) after max_updates with the last model delivered
    and the checkpoint written; by default it stays up, and a policy that comes later gets the model.
    """
    import subprocess
    import sys

    from cq2l_ros.resources import BUNDLED_BAG

    graph = Graph()
    models = []
    listener = graph.node("listener")
    listener.create_subscription(String, "cq2l/policy_model", lambda m: models.append(m.data), MODEL_QOS)
    procs = []
    try:
        for exit_when_done in (True, False):
            ckpt_dir = tmp_path / f"ckpt_{exit_when_done}"
            proc = subprocess.Popen(
                [sys.executable, "-m", "cq2l_ros.nodes.trainer_node", "--ros-args", "-p", f"bags:=['{BUNDLED_BAG}']",
                 "-p", "min_transitions:=100", "-p", "max_updates:=40", "-p", "publish_every:=1000", "-p",
                 f"checkpoint_dir:={ckpt_dir}", "-p", "subscribe:=false", "-p", f"exit_when_done:={exit_when_done}"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            procs.append(proc)
            count = len(models)
            if exit_when_done:
                assert graph.spin_until(lambda p=proc: p.poll() is not None, 120), "the trainer did not exit"
                assert proc.returncode == 0, proc.stderr.read()[-2000:]
                assert "exiting (exit_when_done)" in proc.stderr.read()
            else:
                assert graph.spin_until(lambda n=count: len(models) > n, 120)
                graph.spin_for(2.0)
                assert proc.poll() is None  # still up, serving the model
                late = graph.node("late_policy")
                late_models = []
                late.create_subscription(String, "cq2l/policy_model", lambda m, out=late_models: out.append(m.data),
                                         MODEL_QOS)
                assert graph.spin_until(lambda out=late_models: out, 10)  # transient_local: a late policy gets it
            assert graph.spin_until(lambda n=count: len(models) > n, 10)  # the last model reached the listener
            assert json.loads(models[-1])["metadata"]["updates"] == 40
            assert Checkpoint.load(ckpt_dir / "checkpoint.json").metadata["updates"] == 40
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(15)
        graph.close()


def test_trainer_with_exit_when_done_waits_for_a_late_policy_to_get_the_final_model(graph, tmp_path):
    """Training ends before any policy listens: the trainer waits for exit_wait_subscribers, and the
    policy that comes later gets the final model before the trainer is done; with nobody coming it
    is done after exit_wait_timeout.
    """
    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(100), rows_per_message=10)
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, subscribe=False, max_updates=20, exit_when_done=True,
        exit_wait_subscribers=1, exit_wait_timeout=600.0)))
    assert graph.spin_until(lambda: trainer.finished, 60)
    graph.spin_for(0.5)
    assert not trainer.done.done()  # nobody has the final model yet: still serving
    models = []
    graph.node("late_policy").create_subscription(String, "cq2l/policy_model", lambda m: models.append(m.data),
                                                  MODEL_QOS)
    assert graph.spin_until(lambda: trainer.done.done(), 60)
    assert graph.spin_until(lambda: models, 10)
    assert json.loads(models[-1])["metadata"]["updates"] == 20

    alone = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, subscribe=False, max_updates=20, exit_when_done=True,
        exit_wait_subscribers=2, exit_wait_timeout=0.5)))
    assert graph.spin_until(lambda: alone.done.done(), 60)  # one subscriber of two: done after the timeout


def test_trainer_refuses_exit_when_done_without_max_updates(graph):
    from cq2l_ros.nodes.trainer_node import TrainerNode

    with pytest.raises(ValueError, match="exit_when_done: needs max_updates > 0"):
        TrainerNode(context=graph.context, parameter_overrides=params(exit_when_done=True))


def test_a_diverging_trainer_stops_training_and_stays_up_with_its_last_finite_checkpoint(graph, tmp_path, monkeypatch):
    from diagnostic_msgs.msg import DiagnosticArray

    from cq2l_ros.nodes.trainer_node import TrainerNode

    real = Learner.gradients

    def diverging(self, batch):  # from update 150 on, the loss is no longer a number
        name, grads, stats = real(self, batch)
        if self.updates >= 150:
            stats.td_loss = float("nan")
        return name, grads, stats

    monkeypatch.setattr(Learner, "gradients", diverging)
    bag = write_bag(tmp_path / "bag", make_transitions(100), rows_per_message=10)
    ckpt_dir = tmp_path / "ckpt"
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, subscribe=False, max_updates=1000, checkpoint_every=100,
        checkpoint_dir=str(ckpt_dir), diagnostics_period=0.1)))
    reports = []
    listener = graph.node("diag_listener")
    listener.create_subscription(DiagnosticArray, "/diagnostics", lambda m: reports.extend(
        s.message for s in m.status if "trainer" in s.name), 10)
    assert graph.spin_until(lambda: trainer.finished, 30)
    assert trainer.learner.updates == 150 and "training diverged at update 151" in trainer.divergence
    assert Checkpoint.load(ckpt_dir / "checkpoint.json").metadata["updates"] == 100
    assert graph.spin_until(lambda: reports and reports[-1].startswith("stopped: training diverged"), 5)
    trainer.on_shutdown()  # the learner is still finite (the diverging update was refused): saved
    assert Checkpoint.load(ckpt_dir / "checkpoint.json").metadata["updates"] == 150
