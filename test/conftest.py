"""Test isolation: a ROS domain of this test process's own, DDS over loopback UDP only; one BLAS thread.

Set before rclpy is imported anywhere, so every node of every test in this process (and the
processes it starts) shares one domain that no other test process uses.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
# DDS over UDP on the loopback interface, without Fast DDS's shared-memory transport (the
# default within one host, and what ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST always adds).
# Tests SIGKILL and SIGSTOP node processes on purpose. A killed participant leaves its
# shared-memory port segments in /dev/shm, half-written if it died mid-send, and the next
# participant of the domain to reopen that port id reads them from a native thread (a known
# segmentation fault of Fast DDS, with no Python stack); on a loaded machine live ports can
# also miss Fast DDS's health check and be removed while in use. UDP shares no state between
# processes. The range is SUBNET so that the rmw takes its transports from the profile, which
# keeps every packet on 127.0.0.1. Test processes only: users' nodes keep the defaults.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(Path(__file__).resolve().parent / "data" / "fastdds_loopback_udp.xml")

# One BLAS/OpenMP thread per test process (and the processes it starts), as every entry point
# of the package sets: the suite's small matrices gain nothing from more, and a test run beside
# other work must not fight over the cores. Before numpy is imported anywhere.
from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()

# Property tests: a fixed example sequence by default, so a CI run is reproducible; set
# CQ2L_HYPOTHESIS=explore to search new examples (and run it often before a release).
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, max_examples=2000, print_blob=True)
settings.load_profile("explore" if os.environ.get("CQ2L_HYPOTHESIS") == "explore" else "ci")


@pytest.fixture
def graph():
    """A private rclpy context with its executor (test/rosutil.Graph), closed after the test."""
    from rosutil import Graph

    g = Graph()
    yield g
    g.close()


#: ``CQ2L_TEST_LOG=FILE``: each test's id is appended to FILE as it starts (unbuffered), so a
#: process that dies in native code (a segmentation fault prints no test name) leaves the
#: name of the test it died in as FILE's last line.
_TEST_LOG = os.environ.get("CQ2L_TEST_LOG")
_test_log_fd = os.open(_TEST_LOG, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644) if _TEST_LOG else None


def pytest_runtest_logstart(nodeid, location):
    if _test_log_fd is not None:
        os.write(_test_log_fd, f"{os.getpid()} start {nodeid}\n".encode())
