"""``cq2l robot-transitions``: a robot's logged topics (any ``ros2 bag record`` bag) as a transitions bag.

``add_parser(sub)`` registers the subcommand on the ``cq2l`` subparsers; ``cmd_robot_transitions``
runs it (bad input is the ``cq2l`` command's one-line ``CliError``, exit code 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def robot_bag_metadata(mapping: Any, summary: Any, transitions: Any, source_bag: str, task: Any) -> dict[str, Any]:
    """The package metadata of a transitions bag built from a robot log: task, mapping, counts."""
    from cq2l_ros import __version__

    returns = transitions.episode_returns()
    times = summary.times_ns
    return {
        "obs_dim": mapping.obs_dim,
        "n_actions": mapping.n_actions,
        "task": task.to_dict(),
        "behavior": "robot log",
        "collector": f"cq2l_ros {__version__} robot-transitions",
        "package_version": __version__,
        "source_bag": source_bag,
        "mapping": mapping.to_dict(),
        "mapping_file": mapping.path,
        "robot_summary": summary.to_dict(),
        "episodes": int(len(returns)),
        "mean_return": float(np.mean(returns)) if len(returns) else None,
        "max_return": float(np.max(returns)) if len(returns) else None,
        "collection_start_ns": int(times[0]) if len(times) else None,
        "collection_end_ns": int(times[-1]) if len(times) else None,
    }


def cmd_robot_transitions(args: argparse.Namespace) -> int:
    """`cq2l robot-transitions`: build transitions from a robot bag through a mapping and write them as a bag."""
    from cq2l_ros.cli import CliError
    from cq2l_ros.data.bags import BagError, write_bag
    from cq2l_ros.robot.mapping import MappingError, RobotMapping
    from cq2l_ros.robot.transitions import read_robot_bag
    from cq2l_ros.task import TaskError, resolve_task

    out = Path(args.out)
    if args.rows_per_message < 1:
        raise CliError("--rows-per-message must be >= 1")
    if out.exists():
        raise CliError(f"{out} exists already; choose another -o/--out")
    try:
        mapping = RobotMapping.from_yaml(args.mapping)
        task = resolve_task(args.task, args.env, mapping.obs_dim, mapping.n_actions, source=str(args.task or "task"))
        if (task.obs_dim, task.n_actions) != (mapping.obs_dim, mapping.n_actions):
            raise CliError(f"the task has obs_dim {task.obs_dim} and {task.n_actions} actions, the mapping "
                           f"{mapping.obs_dim} and {mapping.n_actions}")
        transitions, summary = read_robot_bag(args.bag, mapping)
        if not len(transitions):
            raise CliError(f"{args.bag}: no transitions: {summary.line()}")
        meta = robot_bag_metadata(mapping, summary, transitions, str(args.bag), task)
        if args.env:
            meta["env_id"] = args.env  # the robot is that gym task (e.g. the bridge's robot mode)
        write_bag(out, transitions, args.storage, meta, args.rows_per_message, summary.times_ns)
    except (MappingError, BagError, TaskError) as err:
        raise CliError(str(err)) from None
    data = {"bag": str(out), "transitions": len(transitions), **summary.to_dict()}
    if getattr(args, "json", False):
        print(json.dumps(data, indent=2, default=str))
    else:
        print(f"wrote {out}: {summary.line()}")
        print(f"action labels: {summary.ambiguity_line()}")
    return 0


def add_parser(sub: Any) -> None:
    """Register ``robot-transitions`` on the ``cq2l`` subparsers ``sub``."""
    p = sub.add_parser(
        "robot-transitions", help="build a transitions bag from a robot's logged topics through a mapping",
        description="Reads the observation topics, the executed command topic and (optionally) an episode topic "
        "of BAG (any rosbag2 bag, mcap or sqlite3), synchronises the observations, maps each executed command to the "
        "nearest action of the mapping's table, evaluates reward and done, and writes the transitions as a bag "
        "that `cq2l train` reads.",
    )
    p.add_argument("bag", help="rosbag2 bag (directory, .mcap or .db3) recorded on the robot")
    p.add_argument("--mapping", required=True, help="robot mapping YAML (see cq2l_ros.robot.mapping)")
    p.add_argument("-o", "--out", required=True, help="transitions bag to write (must not exist)")
    p.add_argument("--task", default=None, help="task YAML (default: derived from the mapping's obs_dim and actions)")
    p.add_argument("--env", default=None, help="a gym preset task instead of --task (e.g. CartPole-v0)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--rows-per-message", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    p.set_defaults(func=cmd_robot_transitions)
