"""rosbag2 round trips in both storages and every bad-bag case."""

from __future__ import annotations

import numpy as np
import pytest

from cq2l_ros.data.bags import MSGTYPE, TOPIC, BagError, read_bag, read_bags, write_bag
from cq2l_ros.data.codec import (
    CodecError,
    decode_rows,
    layout_dims,
    parse_float32_multiarray_cdr,
    serialize_float32_multiarray_cdr,
)
from cq2l_ros.data.dataset import Transitions


def make_transitions(n: int = 50, seed: int = 0, obs_dim: int = 4, n_actions: int = 2) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32).astype(float)
    done = np.zeros(n, bool)
    done[9::10] = True
    return Transitions(obs, rng.integers(0, n_actions, n), np.ones(n), np.roll(obs, -1, axis=0), done, np.zeros(n, bool))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("rows_per_message", [1, 7])
def test_round_trip(tmp_path, storage, rows_per_message):
    data = make_transitions()
    path = write_bag(tmp_path / "bag", data, storage, {"env_id": "CartPole-v0", "seed": 5}, rows_per_message)
    contents = read_bag(path, obs_dim=4, n_actions=2)
    np.testing.assert_array_equal(contents.transitions.to_rows(), data.to_rows())
    assert contents.metadata == {"env_id": "CartPole-v0", "seed": 5}
    assert contents.storage == storage
    assert contents.messages == -(-50 // rows_per_message)
    single = next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    np.testing.assert_array_equal(read_bag(single).transitions.to_rows(), data.to_rows())
    assert not list(tmp_path.glob(".*partial*"))


def test_readable_by_the_generic_rosbags_reader(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    data = make_transitions(5)
    path = write_bag(tmp_path / "bag", data, rows_per_message=5)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        (conn,) = reader.connections
        assert (conn.topic, conn.msgtype) == (TOPIC, MSGTYPE)
        msg = reader.deserialize(next(reader.messages())[2], conn.msgtype)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == layout_dims(5, 12)
    np.testing.assert_array_equal(msg.data.reshape(5, 12), data.to_rows())


def test_multiple_bags_and_subsets(tmp_path):
    a = write_bag(tmp_path / "a", make_transitions(30, 1))
    b = write_bag(tmp_path / "b", make_transitions(20, 2))
    both = read_bags([a, b], 4).transitions
    assert len(both) == 50
    assert len(both.episode_bounds()) == 5
    first_two = both.select_episodes(range(2))
    assert len(first_two) == 20
    with pytest.raises(ValueError, match="out of range"):
        both.select_episodes([7])


def test_each_bag_ends_its_own_last_episode(tmp_path):
    # 25 rows, episodes of 10: the last 5 rows carry neither flag
    a = write_bag(tmp_path / "a", make_transitions(25, 1))
    b = write_bag(tmp_path / "b", make_transitions(25, 2))
    one = read_bag(a).transitions
    both = read_bags([a, b]).transitions
    assert len(one.episode_bounds()) == 3
    assert len(both.episode_bounds()) == 6
    assert both.episode_bounds()[2] == (20, 25) and both.episode_bounds()[3] == (25, 35)
    assert both.truncated[24] and not both.terminated[24]  # a truncation: the TD target still bootstraps
    np.testing.assert_array_equal(both.terminated[:25], one.terminated)
    assert not both.truncated[-1]  # the last source's tail is still an unfinished episode
    first = both.select_episodes(range(3))
    np.testing.assert_array_equal(first.to_rows()[:, :-1], one.to_rows()[:, :-1])  # all but the truncated flag


def test_the_bundled_bag_twice_holds_twice_its_episodes(capsys):
    import json

    from cq2l_ros.cli import main
    from cq2l_ros.resources import BUNDLED_BAG

    counts = []
    for bags in ([BUNDLED_BAG], [BUNDLED_BAG, BUNDLED_BAG]):
        assert main(["info", *map(str, bags), "--json"]) == 0
        counts.append(json.loads(capsys.readouterr().out))
    once, twice = counts
    assert twice["episodes"] == 2 * once["episodes"]
    assert twice["transitions"] == 2 * once["transitions"]
    assert twice["mean_return"] == pytest.approx(once["mean_return"], rel=1e-12)
    assert (twice["min_return"], twice["max_return"]) == (once["min_return"], once["max_return"])


def _raw_bag(path, topic=TOPIC, msgtype=MSGTYPE, payloads=()):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for i, payload in enumerate(payloads):
            writer.write(conn, i + 1, payload)
    return path


def test_wrong_topic(tmp_path):
    path = _raw_bag(tmp_path / "bag", topic="/other", payloads=[serialize_float32_multiarray_cdr(np.zeros((1, 12)))])
    with pytest.raises(BagError, match=r"bag: no topic /cq2l/transitions in the bag \(topics: \['/other'\]\)"):
        read_bag(path)


def test_wrong_type(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = store.types["std_msgs/msg/String"](data="hi")
    path = _raw_bag(tmp_path / "bag", msgtype="std_msgs/msg/String",
                    payloads=[bytes(store.serialize_cdr(msg, "std_msgs/msg/String"))])
    with pytest.raises(BagError, match="has type std_msgs/msg/String, expected std_msgs/msg/Float32MultiArray"):
        read_bag(path)


def test_width_that_does_not_fit_the_environment(tmp_path):
    path = write_bag(tmp_path / "bag", make_transitions(10, obs_dim=6))
    with pytest.raises(BagError, match=r"message 1: field dimension must have size and stride 12 \(obs_dim 4\), got 16"):
        read_bag(path, obs_dim=4)


def test_non_finite_values(tmp_path):
    rows = make_transitions(10).to_rows()
    rows[3, 1] = np.nan
    path = _raw_bag(tmp_path / "bag", payloads=[serialize_float32_multiarray_cdr(rows)])
    with pytest.raises(BagError, match="must be finite"):
        read_bag(path)


def test_bad_action_for_the_environment(tmp_path):
    path = write_bag(tmp_path / "bag", make_transitions(10, n_actions=3))
    with pytest.raises(BagError, match="actions must be < 2"):
        read_bag(path, obs_dim=4, n_actions=2)


def test_truncated_and_corrupt_files(tmp_path):
    path = write_bag(tmp_path / "bag", make_transitions(500), rows_per_message=1)
    mcap = next(path.glob("*.mcap"))
    raw = mcap.read_bytes()
    mcap.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(BagError, match="bag"):
        read_bag(path)
    mcap.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    with pytest.raises(BagError, match="truncated or corrupt"):
        read_bag(path)
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="cannot open"):
        read_bag(path)


def test_missing_and_empty(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        read_bag(tmp_path / "nothing")
    path = _raw_bag(tmp_path / "bag")
    with pytest.raises(BagError, match="holds no messages"):
        read_bag(path)


def test_existing_bag_is_not_overwritten(tmp_path):
    path = write_bag(tmp_path / "bag", make_transitions(5))
    with pytest.raises(BagError, match="exists already"):
        write_bag(path, make_transitions(5))


def test_interrupted_write_leaves_no_bag(tmp_path):
    from cq2l_ros.data.bags import BagWriter

    with pytest.raises(RuntimeError):
        with BagWriter(tmp_path / "bag") as writer:
            writer.write(make_transitions(5))
            raise RuntimeError("killed")
    assert not (tmp_path / "bag").exists()
    assert list(tmp_path.iterdir()) == []


def test_codec_rejects_bad_layouts():
    rows = make_transitions(3).to_rows()
    good = layout_dims(3, 12)
    np.testing.assert_array_equal(decode_rows(good, 0, rows.ravel(), 4), rows)
    cases = {
        "labels": ([("row", 3, 36), ("field", 12, 12)], 0, rows.ravel()),
        "2 dimensions": ([("transition", 36, 36)], 0, rows.ravel()),
        "data has": (good, 0, rows.ravel()[:-1]),
        "data_offset": (good, 4, rows.ravel()),
        "stride": ([("transition", 3, 30), ("field", 12, 12)], 0, rows.ravel()),
        "1..": ([("transition", 0, 0), ("field", 12, 12)], 0, np.zeros(0)),
    }
    for message, (dims, offset, data) in cases.items():
        with pytest.raises(CodecError, match=message):
            decode_rows(dims, offset, data, 4)
    bad = rows.copy()
    bad[0, 10] = 0.5
    with pytest.raises(CodecError, match="0 or 1"):
        decode_rows(good, 0, bad.ravel(), 4)
    bad = rows.copy()
    bad[0, 4] = 1.5
    with pytest.raises(CodecError, match="integers"):
        decode_rows(good, 0, bad.ravel(), 4)


def test_cdr_parser_matches_rosbags_and_rejects_truncation():
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    rows = make_transitions(4).to_rows()
    raw = serialize_float32_multiarray_cdr(rows)
    msg = store.deserialize_cdr(raw, MSGTYPE)
    assert bytes(store.serialize_cdr(msg, MSGTYPE)) == raw
    dims, offset, data = parse_float32_multiarray_cdr(raw)
    assert dims == layout_dims(4, 12) and offset == 0
    np.testing.assert_array_equal(data, rows.ravel())
    for cut in (2, 10, len(raw) - 3):
        with pytest.raises(CodecError, match="truncated|header"):
            parse_float32_multiarray_cdr(raw[:cut])


def test_hand_serialised_answers_equal_rclpy_messages():
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float32MultiArray, Int32

    from cq2l_ros.data.codec import VectorParser, serialize_int32_cdr, serialize_vector_cdr
    from cq2l_ros.nodes.common import float_array_msg

    for value in (0, 2, -7, 2**31 - 1):
        assert serialize_int32_cdr(value) == serialize_message(Int32(data=value))
    for values in ([0.5, -1.25], [1.0, 2.0, 3.0], []):
        for label in ("action", "observation", "q"):  # padding bytes may differ: compare content
            msg = deserialize_message(serialize_vector_cdr(np.array(values), label), Float32MultiArray)
            assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [(label, len(values), len(values))]
            assert msg.layout.data_offset == 0 and list(msg.data) == values
    parser = VectorParser()
    for values in ([0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8], [1.0, 2.0], [1.0, 2.0, 3.0, 4.0]):
        raw = serialize_message(float_array_msg(values, "observation"))
        dims, offset, data = parser.parse(raw)
        assert dims == [("observation", len(values), len(values))] and offset == 0
        np.testing.assert_array_equal(data, np.array(values, np.float32))
        back = deserialize_message(raw, Float32MultiArray)
        np.testing.assert_array_equal(back.data, data)


# ---- trailing bytes: a message longer than its header says is refused by every decoder ----


def _with_trailing(raw: bytes, extra: bytes = np.float32(1.0).tobytes()) -> bytes:
    return raw + extra


def _rclpy_transitions(rows: np.ndarray) -> bytes:
    """A transitions message as rclpy serialises it (alignment padding bytes left as they fall)."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in layout_dims(*rows.shape)]
    msg.data = rows.astype(np.float32).ravel().tolist()
    return serialize_message(msg)


@pytest.mark.parametrize("extra", [b"\x00\x00\x00\x00", np.float32(1.0).tobytes(), b"\x01", b"\x00" * 8])
def test_cdr_parser_rejects_trailing_bytes(extra):
    raw = serialize_float32_multiarray_cdr(np.array([[0, 5, 6, 7, 1, 0, 0, 5, 6, 7, 0, 0]]))
    with pytest.raises(CodecError, match="after the data"):
        parse_float32_multiarray_cdr(raw + extra)
    with pytest.raises(CodecError, match="after the data"):
        decode_rows_of(raw + extra)


def decode_rows_of(raw: bytes) -> np.ndarray:
    from cq2l_ros.data.codec import decode_message

    return decode_message(raw, 4, 2)


def test_vector_parser_rejects_trailing_bytes_every_time():
    from cq2l_ros.data.codec import VectorParser, serialize_vector_cdr

    good = serialize_vector_cdr(np.array([0.0, 5.0, 6.0, 7.0]), "observation")
    for first in (good, _with_trailing(good)):  # the cached layout comes from a good or a bad message
        parser = VectorParser()
        for raw in (first, _with_trailing(good), _with_trailing(good), good, _with_trailing(good, b"\x00" * 4)):
            if raw == good:
                np.testing.assert_array_equal(parser.parse(raw)[2], [0, 5, 6, 7])
            else:
                with pytest.raises(CodecError, match="after the data"):
                    parser.parse(raw)


def test_decoders_accept_rclpy_alignment_padding_exactly():
    """rclpy leaves whatever bytes it likes in the padding after a label: accepted, values exact."""
    from rclpy.serialization import serialize_message

    from cq2l_ros.data.codec import VectorParser
    from cq2l_ros.nodes.common import float_array_msg

    parser = VectorParser()
    for label in ("", "a", "ab", "abc", "abcd", "observation"):
        for values in ([0.0, 5.0, 6.0, 7.0], [1.5], [0.25, -2.0, 3.0]):
            raw = serialize_message(float_array_msg(values, label))
            for _ in range(2):  # parsed, then sliced by the fast path
                dims, offset, data = parser.parse(raw)
                assert dims == [(label, len(values), len(values))] and offset == 0
                np.testing.assert_array_equal(data, values)
            assert parse_float32_multiarray_cdr(raw)[2].tolist() == values
    rows = make_transitions(3).to_rows()
    np.testing.assert_array_equal(decode_rows_of(_rclpy_transitions(rows)), rows)


def test_bag_reader_rejects_a_message_with_trailing_bytes(tmp_path):
    rows = make_transitions(3).to_rows()
    good = [serialize_float32_multiarray_cdr(rows[i : i + 1]) for i in range(3)]
    cases = {
        "late": [good[0], good[1], _with_trailing(good[2])],  # after the fast path has a header
        "first": [_with_trailing(good[0]), _with_trailing(good[1]), _with_trailing(good[2])],
        "zeros": [good[0], _with_trailing(good[1], b"\x00" * 4), good[2]],
    }
    for name, payloads in cases.items():
        path = _raw_bag(tmp_path / name, payloads=payloads)
        with pytest.raises(BagError, match="after the data"):
            read_bag(path)
    legal = _raw_bag(tmp_path / "rclpy", payloads=[_rclpy_transitions(rows[i : i + 1]) for i in range(3)])
    np.testing.assert_array_equal(read_bag(legal, 4, 2).transitions.to_rows(), rows)


def test_policy_counts_an_observation_with_trailing_bytes_as_malformed(tmp_path):
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from rosutil import Graph

    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.nodes.common import float_array_msg
    from cq2l_ros.nodes.policy_node import PolicyNode

    ckpt = Learner(make_config("cq2l", seed=0)).checkpoint().save(tmp_path / "m.json")
    graph = Graph()
    try:
        node = graph.add(PolicyNode(context=graph.context, parameter_overrides=[Parameter("checkpoint", value=str(ckpt))]))
        good = serialize_message(float_array_msg([0.0, 0.5, 0.25, 0.125], "observation"))
        np.testing.assert_array_equal(node.parse_observation(good), [0.0, 0.5, 0.25, 0.125])
        for raw in (_with_trailing(good), _with_trailing(good), _with_trailing(good, b"\x00" * 4)):
            assert node.parse_observation(raw) is None
        assert node.rejected["malformed"] == 3
        np.testing.assert_array_equal(node.parse_observation(good), [0.0, 0.5, 0.25, 0.125])
    finally:
        graph.close()


# ---- the bag player: validate in one streaming pass, play in a second, hold neither ----


class _PlayerGraph:
    """A Graph with a subscriber that keeps the raw transitions messages it receives."""

    def __init__(self) -> None:
        from rosutil import Graph
        from std_msgs.msg import Float32MultiArray

        from cq2l_ros.nodes.common import TRANSITIONS_QOS, TRANSITIONS_TOPIC

        self.graph = Graph()
        self.received: list[bytes] = []
        self.rows = 0
        self.keep = True
        self.sub = self.graph.node("bag_listener")
        self.sub.create_subscription(Float32MultiArray, TRANSITIONS_TOPIC, self._on_message, TRANSITIONS_QOS, raw=True)

    def _on_message(self, raw: bytes) -> None:
        self.rows += parse_float32_multiarray_cdr(raw)[0][0][1]
        if self.keep:
            self.received.append(raw)

    def player(self, bag, **values):
        from rclpy.parameter import Parameter

        from cq2l_ros.nodes.bag_player_node import BagPlayerNode

        overrides = [Parameter("bag", value=str(bag))] + [Parameter(k, value=v) for k, v in values.items()]
        return self.graph.add(BagPlayerNode(context=self.graph.context, parameter_overrides=overrides))


@pytest.fixture
def player_graph():
    g = _PlayerGraph()
    yield g
    g.graph.close()


def test_player_publishes_every_row_in_order(player_graph, tmp_path):
    from cq2l_ros.data.codec import decode_message

    data = make_transitions(60, seed=3)
    bag = write_bag(tmp_path / "bag", data, rows_per_message=3)
    player = player_graph.player(bag, chunk=7)
    assert player_graph.graph.spin_until(lambda: player.done.done(), 20)
    assert player.exit_code == 0 and player.sent == 20
    assert player_graph.graph.spin_until(lambda: len(player_graph.received) == 20, 10)
    rows = np.concatenate([decode_message(raw, 4, 2) for raw in player_graph.received])
    np.testing.assert_array_equal(rows, data.to_rows())


def _corrupt_last_message_on_disk(bag) -> None:
    """Overwrite the last value of the bag's last message with NaN, in the file itself."""
    mcap = next(bag.glob("*.mcap"))
    raw = bytearray(mcap.read_bytes())
    last = next(reversed(list(iter_messages_of(bag))))
    at = bytes(raw).rfind(last)
    assert at > len(raw) // 2  # late in the file
    raw[at + len(last) - 4 : at + len(last)] = np.float32(np.nan).tobytes()
    mcap.write_bytes(bytes(raw))


def iter_messages_of(bag):
    from cq2l_ros.data.bags import iter_bag_messages

    return (raw for _, raw in iter_bag_messages(bag))


def test_player_publishes_nothing_of_a_bag_corrupt_near_its_end(player_graph, tmp_path):
    bag = write_bag(tmp_path / "bag", make_transitions(500))
    _corrupt_last_message_on_disk(bag)
    with pytest.raises(ValueError, match="must be finite"):
        player_graph.player(bag)
    player_graph.graph.spin_for(0.2)
    assert player_graph.received == [] and player_graph.sub.count_publishers("cq2l/transitions") == 0


def test_player_holds_no_more_than_a_chunk_of_the_bag(player_graph, tmp_path):
    """Python memory while validating and playing a ~12 MB bag stays far below its size."""
    import tracemalloc

    rows = make_transitions(250_000, seed=1)
    bag = write_bag(tmp_path / "bag", rows, rows_per_message=100)
    size = sum(f.stat().st_size for f in bag.iterdir())
    player_graph.keep = False
    tracemalloc.start()
    try:
        player = player_graph.player(bag, chunk=100)
        validation_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        assert player_graph.graph.spin_until(lambda: player.done.done(), 60)
        play_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert player.exit_code == 0 and player_graph.graph.spin_until(lambda: player_graph.rows == 250_000, 10)
    assert size > 10e6
    # Holding the bag would take at least its size (12 MB); a batch and a storage chunk ~3 MB.
    assert validation_peak < size / 3 and play_peak < size / 3, (validation_peak, play_peak, size)


def test_player_fails_if_the_bag_shrinks_between_its_two_passes(player_graph, tmp_path):
    import shutil

    bag = write_bag(tmp_path / "bag", make_transitions(40))
    player = player_graph.player(bag, chunk=7)
    shutil.rmtree(bag)
    write_bag(bag, make_transitions(10))
    assert player_graph.graph.spin_until(lambda: player.done.done(), 20)
    assert player.exit_code == 1 and player.sent == 10
