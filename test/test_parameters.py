"""Live reconfiguration through the parameter services, and the node clock of the recorder.

A second node calls each node's ``set_parameters`` / ``get_parameters`` services, as
``ros2 param set`` / ``get`` do: a live change takes effect, a value out of range or of the
wrong type is refused with a reason and changes nothing, a read-only parameter is refused.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from rosutil import Graph, params
from std_msgs.msg import Float32MultiArray, Int32, String
from test_bags import make_transitions

from cq2l_ros.data.bags import iter_bag_messages, write_bag
from cq2l_ros.data.codec import serialize_float32_multiarray_cdr
from cq2l_ros.nodes.common import TRANSITIONS_QOS


class ParamClient:
    """What ``ros2 param set`` / ``get`` do: calls to a node's parameter services."""

    def __init__(self, graph: Graph, target: str) -> None:
        self.graph = graph
        self.node = graph.node(f"param_client_{target}")
        self.set_client = self.node.create_client(SetParameters, f"/{target}/set_parameters")
        self.get_client = self.node.create_client(GetParameters, f"/{target}/get_parameters")
        assert graph.spin_until(lambda: self.set_client.service_is_ready() and self.get_client.service_is_ready())

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.graph.spin_until(future.done, 10)
        return future.result()

    def set(self, **values):
        """The one ``SetParametersResult`` of setting ``values`` (one parameter per call, as ros2 param set)."""
        (name, value), = values.items()
        response = self._call(self.set_client, SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        return response.results[0]

    def get(self, name: str):
        response = self._call(self.get_client, GetParameters.Request(names=[name]))
        return parameter_value_to_python(response.values[0])


def publish_rows(graph: Graph, pub, n: int) -> None:
    for i in range(n):
        pub.publish(serialize_float32_multiarray_cdr(make_transitions(1, seed=i).to_rows()))


# ---- bag_recorder_node ---------------------------------------------------------------------------


def test_recorder_max_messages_is_live_and_read_only_parameters_are_refused(graph, tmp_path):
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode

    out = tmp_path / "bag"
    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(output=str(out))))
    client = ParamClient(graph, "bag_recorder_node")

    refused = client.set(max_messages=-1)  # out of range
    assert not refused.successful and "max_messages" in refused.reason
    assert recorder.max_messages == 0 and client.get("max_messages") == 0
    refused = client.set(max_messages=2.5)  # wrong type
    assert not refused.successful and client.get("max_messages") == 0
    for name, value in (("output", str(tmp_path / "elsewhere")), ("storage", "sqlite3"), ("obs_dim", 4)):
        refused = client.set(**{name: value})
        assert not refused.successful and "read-only" in refused.reason and name in refused.reason
    assert recorder.output == str(out) and client.get("output") == str(out)

    assert client.set(max_messages=3).successful
    assert recorder.max_messages == 3 and client.get("max_messages") == 3
    pub = graph.node("sender").create_publisher(Float32MultiArray, "cq2l/transitions", TRANSITIONS_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0)
    publish_rows(graph, pub, 5)
    assert graph.spin_until(recorder.done.done, 10)  # stops at 3, as set at run time
    assert recorder.writer.messages == 3


def test_recorder_stamps_with_the_node_clock_in_sim_time(graph, tmp_path):
    from cq2l_ros.nodes.bag_recorder_node import BagRecorderNode

    out = tmp_path / "bag"
    recorder = graph.add(BagRecorderNode(context=graph.context, parameter_overrides=params(
        output=str(out), use_sim_time=True)))
    sender = graph.node("sim")
    clock_pub = sender.create_publisher(Clock, "/clock", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pub = sender.create_publisher(Float32MultiArray, "cq2l/transitions", TRANSITIONS_QOS)
    assert graph.spin_until(lambda: pub.get_subscription_count() > 0 and clock_pub.get_subscription_count() > 0)
    stamps = []
    for seconds in (1234, 1300):
        clock_pub.publish(Clock(clock=Time(sec=seconds, nanosec=5)))
        assert graph.spin_until(lambda s=seconds: recorder.get_clock().now().nanoseconds == s * 10**9 + 5)
        publish_rows(graph, pub, 1)
        stamps.append(seconds * 10**9 + 5)
        count = len(stamps)
        assert graph.spin_until(lambda n=count: recorder.writer is not None and recorder.writer.messages == n)
    recorder.on_shutdown()
    assert [t for t, _ in iter_bag_messages(out)] == stamps


# ---- bag_player_node -----------------------------------------------------------------------------


def test_player_rate_is_live(graph, tmp_path):
    from cq2l_ros.nodes.bag_player_node import BagPlayerNode

    bag = write_bag(tmp_path / "bag", make_transitions(40), rows_per_message=1)
    received = []
    graph.node("taker").create_subscription(Float32MultiArray, "cq2l/transitions", received.append, TRANSITIONS_QOS)
    player = graph.add(BagPlayerNode(context=graph.context, parameter_overrides=params(bag=str(bag), rate=1.0)))
    client = ParamClient(graph, "bag_player_node")
    assert graph.spin_until(lambda: len(received) >= 1, 10)
    refused = client.set(rate=-2.0)
    assert not refused.successful and "rate" in refused.reason and player.rate == 1.0
    refused = client.set(bag=str(tmp_path / "other"))
    assert not refused.successful and "read-only" in refused.reason
    assert client.set(rate=0.0).successful  # 40 messages at 1/s would take 40 s
    assert graph.spin_until(lambda: player.done.done() and len(received) == 40, 10)
    assert player.exit_code == 0
    np.testing.assert_array_equal(np.array([m.data[0] for m in received]), make_transitions(40).obs[:, 0].astype(np.float32))


# ---- trainer_node --------------------------------------------------------------------------------


def test_trainer_publish_every_and_the_gate_are_live(graph, tmp_path):
    from cq2l_ros.checkpoint import Checkpoint
    from cq2l_ros.nodes.common import MODEL_QOS
    from cq2l_ros.nodes.trainer_node import TrainerNode

    bag = write_bag(tmp_path / "bag", make_transitions(100), rows_per_message=10)
    trainer = graph.add(TrainerNode(context=graph.context, parameter_overrides=params(
        bags=[str(bag)], min_transitions=1, subscribe=False, publish_every=10**9)))
    models = []
    graph.node("listener").create_subscription(String, "cq2l/policy_model", models.append, MODEL_QOS)
    client = ParamClient(graph, "trainer_node")
    assert graph.spin_until(lambda: trainer.learner.updates >= 20, 120)  # the first update may compile kernels
    assert models == []  # publish_every = 10**9: nothing yet

    refused = client.set(publish_every=0)
    assert not refused.successful and "publish_every" in refused.reason and trainer.publish_every == 10**9
    for name, value in (("env_id", "Acrobot-v1"), ("capacity", 5), ("alpha", 0.5), ("max_updates", 7)):
        refused = client.set(**{name: value})
        assert not refused.successful and "read-only" in refused.reason, name
    assert client.get("env_id") == "CartPole-v0" and client.get("max_updates") == 0

    assert client.set(publish_every=7).successful
    assert graph.spin_until(lambda: len(models) >= 2, 30)
    assert all(Checkpoint.from_json(m.data).metadata["updates"] % 7 == 0 for m in models)

    assert trainer.gate is None
    refused = client.set(gate_criterion="nope")
    assert not refused.successful and "one of" in refused.reason and client.get("gate_criterion") == "fqe"
    assert client.set(deploy_gate=True).successful and trainer.gate is not None
    assert trainer.gate.criterion == "fqe"
    assert client.set(gate_criterion="td").successful and trainer.gate.criterion == "td"
    assert client.set(gate_tolerance=0.25).successful and trainer.gate.tolerance == 0.25
    assert client.set(deploy_gate=False).successful and trainer.gate is None


# ---- gym_bridge_node -----------------------------------------------------------------------------


def test_bridge_epsilon_is_live_and_its_pairing_bounds_are_read_only(graph):
    from cq2l_ros.data.codec import decode_message
    from cq2l_ros.nodes.common import IO_QOS
    from cq2l_ros.nodes.gym_bridge_node import GymBridgeNode

    policy = graph.node("always_zero")  # a policy that always answers action 0
    answer = policy.create_publisher(Int32, "action", IO_QOS)
    policy.create_subscription(Float32MultiArray, "observation", lambda _m: answer.publish(Int32(data=0)), IO_QOS)
    actions = []
    policy.create_subscription(Float32MultiArray, "cq2l/transitions",
                               lambda raw: actions.extend(decode_message(raw, 4)[:, 4].astype(int)), TRANSITIONS_QOS,
                               raw=True)
    bridge = graph.add(GymBridgeNode(context=graph.context, parameter_overrides=params(
        mode="epsilon", epsilon=0.0, episodes=100)))
    client = ParamClient(graph, "gym_bridge_node")
    assert graph.spin_until(lambda: len(actions) >= 20)
    assert set(actions) == {0}  # epsilon 0: the policy's action every time
    for name, value in (("timeout", 5.0), ("grace", 0.01), ("mode", "greedy")):
        refused = client.set(**{name: value})
        assert not refused.successful and "read-only" in refused.reason, name
    refused = client.set(epsilon=1.5)
    assert not refused.successful and bridge.epsilon == 0.0
    assert client.set(epsilon=1.0).successful
    start = len(actions)
    assert graph.spin_until(lambda: len(actions) >= start + 40)
    assert 1 in actions[start + 20:]  # random now: all 20 zero has probability 2**-20


# ---- policy_node ---------------------------------------------------------------------------------


def test_policy_shots_and_noise_are_live_and_bad_values_change_nothing(graph, tmp_path):
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.nodes.common import IO_QOS
    from cq2l_ros.nodes.common import float_array_msg as obs_msg
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=4)).checkpoint().save(tmp_path / "m.json")
    node = graph.add(PolicyNode(context=graph.context, parameter_overrides=params(checkpoint=str(ckpt))))
    user = graph.node("user")
    obs_pub = user.create_publisher(Float32MultiArray, "observation", IO_QOS)
    q_values = []
    user.create_subscription(Float32MultiArray, "q_values", lambda m: q_values.append(list(m.data)), IO_QOS)
    client = ParamClient(graph, "policy_node")
    assert graph.spin_until(lambda: obs_pub.get_subscription_count() > 0 and node.count_subscribers("q_values") > 0)

    def answers(n: int) -> list[list[float]]:
        start = len(q_values)
        for _ in range(n):
            obs_pub.publish(obs_msg([0.3, -0.1, 0.2, 0.5], "observation"))
        assert graph.spin_until(lambda: len(q_values) == start + n)
        return q_values[start:]

    exact = answers(3)
    assert exact[0] == exact[1] == exact[2]  # shots = 0: the exact readout
    refused = client.set(shots=-5)
    assert not refused.successful and node.shots == 0
    refused = client.set(noise="depol1=banana")
    assert not refused.successful and refused.reason.startswith("parameter noise:") and node.noise is None
    assert client.get("noise") == ""
    for name, value in (("checkpoint", ""), ("seed", 9), ("queue_depth", 3)):
        refused = client.set(**{name: value})
        assert not refused.successful and "read-only" in refused.reason, name
    refused = client.set(mapping_file="robot_cartpole.yaml")  # live, but no switch of interface (test_live_mapping)
    assert not refused.successful and "interface" in refused.reason and client.get("mapping_file") == ""
    assert answers(2) == exact[:2]  # nothing changed

    assert client.set(shots=200).successful and node.shots == 200
    sampled = answers(3)
    assert len({tuple(q) for q in sampled}) > 1  # each readout sampled now
    assert client.set(shots=0).successful
    assert client.set(noise="depol1=0.05,readout=0.05").successful and node.noise is not None
    noisy = answers(1)[0]
    assert noisy != exact[0]
    assert client.set(noise="").successful and node.noise is None and answers(1)[0] == exact[0]
