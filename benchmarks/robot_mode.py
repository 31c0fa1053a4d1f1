"""CartPole-v0 driven as a robot (JointState / Float64 through a mapping) against the lock-step bridge.

    python benchmarks/robot_mode.py [--checkpoint FILE] [--episodes 100] [--rates 50 500]
                                    [--json FILE] [--quick]

One checkpoint (``--checkpoint``, or one trained here on the bundled bag: CQ2L, seed 2, 10,000
updates) plays the protocol's test episodes (run seed ``--seed``, never looked at by any
choice) three ways, each a policy_node and a gym_bridge_node in their own processes, one
configuration at a time:

- ``lockstep``: observation (Float32MultiArray) -> policy_node -> action (Int32) -> step;
- ``robot_<R>hz``: the robot interface at R ticks per second (50 Hz is real time for
  CartPole's 0.02 s step): joint_states (sensor_msgs/JointState) -> policy_node with
  config/robot_cartpole.yaml -> cmd (std_msgs/Float64) -> the next tick applies the newest.

Reported for each: the return of every episode, mean with a 95% interval, stale-command ticks
(robot: ticks that held the last command because none newer had come), and latency p50 / p99
(lock-step: observation sent -> action received; robot: the control loop, state stamp ->
command received, both by the bridge). Also each robot run's mean return relative to the
lock-step one, and the returns of the checkpoint played directly in one process on the same
episodes (no DDS), the reference both should match.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(151 + os.getpid() % 50))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()

import numpy as np  # noqa: E402

from cq2l_ros import protocol  # noqa: E402
from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy  # noqa: E402
from cq2l_ros.evaluation import evaluate_policy  # noqa: E402

MAPPING = ROOT / "config" / "robot_cartpole.yaml"
ENV_ID = "CartPole-v0"


def train_checkpoint(path: Path, updates: int = 10_000, seed: int = 2) -> Path:
    """A CQ2L policy trained on the bundled CartPole bag (validation return 200 at 10,000 updates, seed 2)."""
    from cq2l_ros.data.bags import read_bag
    from cq2l_ros.learners import Learner, make_config
    from cq2l_ros.resources import BUNDLED_BAG
    from cq2l_ros.training import train_offline

    learner = Learner(make_config("cq2l", seed=seed))
    train_offline(learner, read_bag(BUNDLED_BAG, 4, 2).transitions, updates, eval_every=0, eval_episodes=1)
    learner.checkpoint({"updates": updates, "dataset": "bundled cartpole_dqn bag"},
                       include_training_state=False).save(path)
    return path


def node(module: str, namespace: str, params: dict, log: Path) -> subprocess.Popen:
    """``python -m cq2l_ros.nodes.<module>`` in ``namespace`` with ``params``, logging to ``log``."""
    args = [sys.executable, "-m", f"cq2l_ros.nodes.{module}", "--ros-args", "-r", f"__ns:={namespace}"]
    for name, value in params.items():
        args += ["-p", f"{name}:={value}"]
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            cwd=ROOT)


def stop(proc: subprocess.Popen) -> None:
    """SIGINT, then kill after 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_config(name: str, checkpoint: Path, episodes: int, seed: int, workdir: Path,
               rate_hz: float | None) -> dict:
    """Play ``episodes`` test episodes through one configuration; the bridge's summary."""
    namespace = f"/robot_bench_{name}"
    summary_file = workdir / f"{name}.json"
    policy_params = {"checkpoint": str(checkpoint), "subscribe_model": "false", "publish_q_values": "false"}
    bridge_params = {"env_id": ENV_ID, "episodes": episodes, "seed": seed, "split": protocol.TEST,
                     "summary_file": str(summary_file), "publish_transitions": "false"}
    if rate_hz is not None:
        policy_params["mapping_file"] = str(MAPPING)
        bridge_params.update(interface="robot", rate_hz=float(rate_hz))
    policy = node("policy_node", namespace, policy_params, workdir / f"{name}_policy.log")
    try:
        time.sleep(1.0)  # the policy up first: no start-up copies to settle in lock-step
        bridge = node("gym_bridge_node", namespace, bridge_params, workdir / f"{name}_bridge.log")
        limit = 120 + (episodes * 200 / rate_hz * 1.5 if rate_hz else episodes * 5)
        try:
            code = bridge.wait(limit)
        except subprocess.TimeoutExpired:
            stop(bridge)
            raise RuntimeError(f"{name}: the bridge did not finish in {limit:.0f}s "
                               f"(log: {workdir / (name + '_bridge.log')})") from None
    finally:
        stop(policy)
    if code != 0 or not summary_file.exists():
        raise RuntimeError(f"{name}: the bridge exited {code} (log: {workdir / (name + '_bridge.log')})")
    return json.loads(summary_file.read_text())


def interval(returns: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its normal 95% interval."""
    values = np.asarray(returns, dtype=float)
    half = 1.96 * values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return float(values.mean()), float(half)


def report(name: str, summary: dict) -> dict:
    """The figures of one configuration."""
    mean, half = interval(summary["returns"])
    row = {"returns": summary["returns"], "mean_return": mean, "ci95": half,
           "latency_p50_ms": summary["latency_p50_ms"], "latency_p99_ms": summary["latency_p99_ms"],
           "latency_max_ms": summary["latency_max_ms"], "steps": summary["steps"]}
    if summary.get("interface") == "robot":
        row.update(rate_hz=summary["rate_hz"], ticks=summary["ticks"], stale_command_ticks=summary["stale_command_ticks"],
                   stale_fraction=summary["stale_command_ticks"] / max(1, summary["ticks"]),
                   commands=summary["commands"])
    else:
        row.update(stale_command_ticks=None, missing_answers=summary["missing_answers"],
                   late_answers=summary["late_answers"])
    return row


def main() -> int:
    """Run the configurations one after another and print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, help="policy to serve (default: train one on the bundled bag)")
    parser.add_argument("--episodes", type=int, default=100, help="test episodes per configuration")
    parser.add_argument("--seed", type=int, default=0, help="run seed of the protocol's test episodes")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 500.0], help="robot tick rates (Hz)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--quick", action="store_true", help="smoke run: 3 episodes, 500 Hz only")
    parser.add_argument("--workdir", type=Path, help="logs and summaries (default: a temporary folder)")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.rates = 3, [500.0]
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="robot_mode_"))
    workdir.mkdir(parents=True, exist_ok=True)
    checkpoint = args.checkpoint or train_checkpoint(workdir / "checkpoint.json")
    policy = GreedyPolicy(Checkpoint.load(checkpoint))
    # Played in one process, as the lock-step bridge sends observations (float32 on the wire).
    direct = evaluate_policy(lambda o: int(policy.act(np.asarray(o, np.float32).astype(float))), ENV_ID,
                             args.episodes, args.seed, protocol.TEST).returns
    results: dict = {"env_id": ENV_ID, "checkpoint": str(checkpoint), "episodes": args.episodes,
                     "split": protocol.TEST, "seed": args.seed, "workdir": str(workdir),
                     "direct": {"returns": direct, "mean_return": interval(direct)[0], "ci95": interval(direct)[1]},
                     "configs": {}}
    print(f"checkpoint {checkpoint}; {args.episodes} test episodes of run seed {args.seed}; logs in {workdir}")
    print(f"direct (one process): mean return {results['direct']['mean_return']:.2f}")
    configs = [("lockstep", None)] + [(f"robot_{r:g}hz", r) for r in args.rates]
    for name, rate in configs:
        started = time.monotonic()
        row = report(name, run_config(name, checkpoint, args.episodes, args.seed, workdir, rate))
        row["wall_s"] = time.monotonic() - started
        results["configs"][name] = row
        stale = "" if row["stale_command_ticks"] is None else (
            f", stale-command ticks {row['stale_command_ticks']} of {row['ticks']} ({100 * row['stale_fraction']:.2f}%)")
        print(f"{name}: mean return {row['mean_return']:.2f} +- {row['ci95']:.2f}; latency p50 "
              f"{row['latency_p50_ms']:.3f} ms, p99 {row['latency_p99_ms']:.3f} ms{stale} ({row['wall_s']:.0f} s)")
    base = results["configs"]["lockstep"]["mean_return"]
    results["relative_to_lockstep"] = {name: (row["mean_return"] - base) / base
                                       for name, row in results["configs"].items() if name != "lockstep"}
    for name, rel in results["relative_to_lockstep"].items():
        print(f"{name} vs lockstep: {100 * rel:+.2f}% mean return")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
