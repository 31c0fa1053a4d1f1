"""bag_recorder_node recording typed robot topics (``topics``) into a bag rosbags reads back, and
the task in the bag metadata (the recorder's and ``cq2l collect``'s, one schema).
"""

from __future__ import annotations

from cq2l_ros.task import preset


def test_collection_metadata_names_the_task():
    from cq2l_ros.behavior import collect

    made = collect("MountainCar-v0", 20, "random", seed=0)
    assert made.metadata["task"] == preset("MountainCar-v0").to_dict()
