"""Transitions: the message codec, rosbag2 read/write and the replay dataset."""
