"""The main job (``make demo`` / ``cq2l demo``)."""

from __future__ import annotations

import argparse

from cq2l_ros.bench import format_report, run_bench


def run_demo(args: argparse.Namespace) -> int:
    """Build the CartPole circuit and print its benchmark."""
    print(format_report(run_bench(["CartPole-v0"], pennylane=None, quick=True, memory_calls=10_000)))
    return 0
