"""The package's approximate-time synchroniser (message_filters' Python policy)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cq2l_ros.robot.sync import ApproximateTimeSynchronizer

MS = 1_000_000


def make(topics=("a", "b"), queue_size=10, slop=0.01):
    return ApproximateTimeSynchronizer(list(topics), queue_size, slop)


def test_pairs_in_order():
    sync = make()
    sets = []
    for k in range(5):
        assert sync.add("a", k * 20 * MS, f"a{k}") is None
        sets.append(sync.add("b", k * 20 * MS + 3 * MS, f"b{k}"))
    assert sets == [{"a": f"a{k}", "b": f"b{k}"} for k in range(5)]
    assert sync.matched == 5 and sync.pending("a") == sync.pending("b") == 0


def test_out_of_order_arrival_matches_by_stamp():
    sync = make()
    assert sync.add("a", 0, "a0") is None
    assert sync.add("a", 20 * MS, "a1") is None
    assert sync.add("b", 21 * MS, "b1") == {"a": "a1", "b": "b1"}
    # b0 arrives late, after b1: it still pairs with a0 of its own time.
    assert sync.add("b", 1 * MS, "b0") == {"a": "a0", "b": "b0"}


def test_nearest_candidate_wins():
    sync = make(slop=0.02)
    sync.add("b", 90 * MS, "b_far")
    sync.add("b", 105 * MS, "b_near")
    assert sync.add("a", 100 * MS, "a") == {"a": "a", "b": "b_near"}
    assert sync.pending("b") == 1


def test_slop_edges():
    sync = make(slop=0.01)
    sync.add("a", 0, "a0")
    assert sync.add("b", 10 * MS, "b_exactly_slop") is None  # strict: exactly slop apart never matches
    sync2 = make(slop=0.01)
    sync2.add("a", 0, "a0")
    assert sync2.add("b", 10 * MS - 1, "b_just_inside") == {"a": "a0", "b": "b_just_inside"}


def test_topic_that_stops_forms_no_sets_and_queues_stay_bounded():
    sync = make(queue_size=4)
    for k in range(3):
        sync.add("a", k * 20 * MS, k)
        assert sync.add("b", k * 20 * MS, k) == {"a": k, "b": k}
    for k in range(3, 13):  # b stops
        assert sync.add("a", k * 20 * MS, k) is None
    assert sync.pending("a") == 4 and sync.dropped == 6
    # b comes back: matches a's newest kept message of its time; the dropped ones are gone.
    assert sync.add("b", 12 * 20 * MS, "b12") == {"a": 12, "b": "b12"}
    assert sync.add("b", 5 * 20 * MS, "b5") is None


def test_overflow_drops_the_oldest_even_if_it_is_the_new_one():
    sync = make(queue_size=2)
    sync.add("a", 50 * MS, "a50")
    sync.add("a", 60 * MS, "a60")
    assert sync.add("a", 10 * MS, "a10") is None  # older than everything kept: dropped at once
    assert sync.dropped == 1 and sync.pending("a") == 2
    assert sync.add("b", 10 * MS, "b10") is None


def test_same_stamp_replaces():
    sync = make()
    sync.add("a", 0, "first")
    sync.add("a", 0, "second")
    assert sync.add("b", 0, "b") == {"a": "second", "b": "b"}


def test_single_topic_passes_through_and_three_topics_need_all():
    single = make(topics=("a",))
    assert single.add("a", 5, "m") == {"a": "m"}
    three = make(topics=("a", "b", "c"), slop=0.01)
    three.add("a", 0, "a")
    assert three.add("b", 4 * MS, "b") is None
    assert three.add("c", 12 * MS, "c_too_far_from_a") is None  # span 12 ms >= slop
    assert three.add("c", 6 * MS, "c") == {"a": "a", "b": "b", "c": "c"}


def test_bad_arguments():
    for kwargs in ({"slop": 0}, {"slop": -1}, {"queue_size": 0}, {"topics": ()}, {"topics": ("a", "a")}):
        with pytest.raises(ValueError):
            make(**kwargs)
    with pytest.raises(KeyError, match="not synchronised"):
        make().add("z", 0, None)


@given(st.lists(st.tuples(st.sampled_from("ab"), st.integers(0, 200)), max_size=60),
       st.integers(1, 5), st.integers(1, 30))
def test_sets_span_less_than_slop_and_use_each_message_once(arrivals, queue_size, slop_ms):
    sync = make(queue_size=queue_size, slop=slop_ms / 1000)
    seen = set()
    for i, (topic, stamp_ms) in enumerate(arrivals):
        matched = sync.add(topic, stamp_ms * MS, (i, stamp_ms))
        if matched is None:
            continue
        stamps = [s for _, s in matched.values()]
        assert max(stamps) - min(stamps) < slop_ms
        assert (i, stamp_ms) in matched.values()  # the message that completed the set is in it
        ids = {m for m, _ in matched.values()}
        assert not ids & seen
        seen |= ids
    assert sync.pending("a") <= queue_size and sync.pending("b") <= queue_size
