"""MountainCar-v0 as a robot, the whole round trip, against the gym path on the same data.

    python benchmarks/robot_mountaincar.py [--episodes 50] [--test-episodes 50] [--rate 50]
                                           [--epsilon 0.2] [--seed 0] [--json FILE]

The robot path, each node in its own process, as a user would run it:

1. record: the simulated MountainCar robot (gym_bridge_node, robot interface: ``joint_states``
   with joint ``car``, a ``std_msgs/Float64MultiArray`` command on ``cmd``, ``reward`` and
   ``episode_end`` reported with each step) driven by a behaviour policy (run from this file:
   energy pumping, push with the velocity, with a uniformly random action at rate
   ``--epsilon``), logged by bag_recorder_node; ``--episodes`` episodes from the protocol's
   validation reset states of ``--seed``;
2. ``cq2l robot-transitions LOG --mapping config/robot_mountaincar.yaml --env MountainCar-v0``;
3. ``cq2l train`` at its defaults for MountainCar-v0 (config/mountaincar.yaml: CQ2L, alpha 4,
   lambda_init data, 60,000 updates), seed ``--seed``;
4. serve it: policy_node with the mapping, driving the robot on ``--test-episodes`` of the
   protocol's test episodes.

The gym path on the same data budget: the same behaviour on the same episodes (the same reset
states) played on the gym task itself, in one process, one decision per step; its transitions
written as a dataset bag, ``cq2l train`` with the same flags, and the checkpoint played on the
same test episodes by the package's evaluation (``evaluate_policy``). The behaviour's random
choices are a function of the physical state (a generator seeded by the state's bits and
``--seed``), so where the robot applied every answer at its own tick the two logs hold the same
steps: the data are equal, not only their size (the figures say how many episodes agree).

Reported: each path's data (transitions, episodes, the behaviour's mean return), the test mean
return of each with a 95% interval, the robot checkpoint also played in one process (the
serving's share of a difference), and the robot path's mean return relative to the gym path's,
raw (``(robot - gym) / |gym|``) and normalised by random play (``(R + 200) / (gym + 200)``:
random play never reaches the flag, -200). The exit code is 1 when the raw difference is beyond
``--tolerance`` (5%).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(51 + os.getpid() % 50))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stress_common import stop_process as stop  # noqa: E402

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()

import numpy as np  # noqa: E402

from cq2l_ros import protocol  # noqa: E402

ENV_ID = "MountainCar-v0"
MAPPING = ROOT / "config" / "robot_mountaincar.yaml"
COMMAND_TYPE = "std_msgs/msg/Float64MultiArray"
TOPICS = "[joint_states,cmd,episode,reward,episode_end]"
RANDOM_RETURN = -200.0  # random play on MountainCar-v0 never reaches the flag


def behaviour_action(position: float, velocity: float, epsilon: float, seed: int) -> int:
    """Energy pumping (push with the velocity) with a random action at rate ``epsilon``; the
    random draw is seeded by the state itself, so the same state gets the same action on both paths.
    """
    bits = np.array([position, velocity], dtype=np.float64).view(np.uint64)
    rng = np.random.default_rng([seed, int(bits[0]), int(bits[1])])
    if rng.random() < epsilon:
        return int(rng.integers(3))
    return 2 if velocity >= 0 else 0


def behaviour_node(epsilon: float, seed: int) -> None:
    """The behaviour policy as a node (``--behaviour``): one Float64MultiArray push per joint state."""
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from cq2l_ros.nodes.robot_io import COMMAND_QOS

    rclpy.init()
    node = rclpy.create_node("energy_behaviour")
    pub = node.create_publisher(Float64MultiArray, "cmd", COMMAND_QOS)

    def answer(msg: JointState) -> None:
        action = behaviour_action(msg.position[0], msg.velocity[0], epsilon, seed)
        pub.publish(Float64MultiArray(data=[float(action - 1)]))

    node.create_subscription(JointState, "joint_states", answer, COMMAND_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def start(args: list[str], log: Path) -> subprocess.Popen:
    """A process of this interpreter, its output in ``log``."""
    return subprocess.Popen([sys.executable, *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, cwd=ROOT)




def cq2l(*args: str, log: Path) -> str:
    """Run the ``cq2l`` command line; its standard output, its errors in ``log``, an error if it fails."""
    with log.open("w") as err:
        done = subprocess.run([sys.executable, "-m", "cq2l_ros", *args], stdout=subprocess.PIPE, stderr=err,
                              cwd=ROOT, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"cq2l {args[0]} exited {done.returncode} (log: {log})")
    return done.stdout


def robot_node(name: str, params: dict, log: Path) -> subprocess.Popen:
    """A package node with ``params`` (``-p`` each)."""
    args = ["-m", f"cq2l_ros.nodes.{name}", "--ros-args"]
    for key, value in params.items():
        args += ["-p", f"{key}:={value}"]
    return start(args, log)


def bridge_params(episodes: int, rate: float, seed: int, split: str, summary: Path) -> dict:
    return {"interface": "robot", "env_id": ENV_ID, "command_type": COMMAND_TYPE, "rate_hz": rate,
            "episodes": episodes, "seed": seed, "split": split, "publish_transitions": "false",
            "startup_timeout": 120.0, "summary_file": str(summary)}


def wait_bridge(bridge: subprocess.Popen, steps: int, rate: float, log: Path) -> None:
    limit = 120 + 2.0 * steps / rate
    try:
        code = bridge.wait(limit)
    except subprocess.TimeoutExpired:
        stop(bridge)
        raise RuntimeError(f"the robot did not finish in {limit:.0f}s (log: {log})") from None
    if code != 0:
        raise RuntimeError(f"the robot exited {code} (log: {log})")


def record(workdir: Path, episodes: int, rate: float, epsilon: float, seed: int) -> tuple[Path, dict]:
    """Step 1: the robot's log (bag) and the robot's own summary."""
    bag, summary = workdir / "robot_log", workdir / "record_summary.json"
    rec_log = workdir / "recorder.log"
    rec = robot_node("bag_recorder_node", {"output": str(bag), "topics": TOPICS}, rec_log)
    bridge = behaviour = None
    try:
        bridge = robot_node("gym_bridge_node", bridge_params(episodes, rate, seed, protocol.VALIDATION, summary),
                            workdir / "record_robot.log")
        deadline = time.monotonic() + 60
        # The robot's topics are recorded before the behaviour starts (it waits at its start state).
        while not all(f"recording /{t} (" in rec_log.read_text() for t in ("joint_states", "reward", "episode_end")):
            if time.monotonic() > deadline or rec.poll() is not None or bridge.poll() is not None:
                raise RuntimeError(f"the recorder did not subscribe (log: {rec_log})")
            time.sleep(0.1)
        behaviour = start([__file__, "--behaviour", "--epsilon", str(epsilon), "--seed", str(seed)],
                          workdir / "behaviour.log")
        wait_bridge(bridge, episodes * 200, rate, workdir / "record_robot.log")
        time.sleep(0.5)  # the last messages reach the recorder
    finally:
        code = stop(rec)
        for proc in (behaviour, bridge):
            if proc is not None:
                stop(proc)
    if code != 0 or not bag.exists():
        raise RuntimeError(f"the recorder exited {code} (log: {rec_log})")
    return bag, json.loads(summary.read_text())


def gym_episodes(path: Path, actions_per_episode: list[list[int]] | int, epsilon: float, seed: int):
    """Gym-path data from the protocol's validation reset states of ``seed``, as a dataset bag, and
    its episodes' returns: each episode plays the given actions in order (a list per episode), or
    the behaviour itself, one decision per step (an episode count).
    """
    from cq2l_ros.data.bags import write_bag
    from cq2l_ros.data.dataset import Transitions
    from cq2l_ros.evaluation import make_env

    replay = not isinstance(actions_per_episode, int)
    episodes = len(actions_per_episode) if replay else actions_per_episode
    env = make_env(ENV_ID)
    rows, returns = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=protocol.episode_seed(protocol.VALIDATION, seed, episode))
        total, done, step = 0.0, False, 0
        while not done:
            if replay:
                planned = actions_per_episode[episode]
                if step >= len(planned):  # the robot's episode ended here, the task's goes on
                    rows[-1][-1] = 1.0
                    break
                action = planned[step]
            else:
                action = behaviour_action(*(float(v) for v in env.unwrapped.state), epsilon, seed)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rows.append([*obs, action, reward, *next_obs, float(terminated), float(truncated)])
            total += float(reward)
            obs, done, step = next_obs, terminated or truncated, step + 1
        returns.append(total)
    env.close()
    transitions = Transitions.from_rows(np.array(rows), 2)
    source = "the robot log's actions replayed" if replay else f"energy pumping, epsilon {epsilon}"
    write_bag(path, transitions, metadata={"env_id": ENV_ID, "behaviour": source})
    return transitions, returns


def agreement(robot, gym) -> int:
    """Transitions that are the same step in both datasets (states within float32 rounding)."""
    if len(robot) != len(gym):
        return 0  # no step-by-step correspondence
    same = (np.all(np.abs(robot.obs - gym.obs) <= 1e-6, axis=1) & (robot.actions == gym.actions)
            & np.all(np.abs(robot.next_obs - gym.next_obs) <= 1e-6, axis=1) & (robot.rewards == gym.rewards)
            & (robot.terminated == gym.terminated))
    return int(same.sum())


def serve(workdir: Path, checkpoint: Path, episodes: int, rate: float, seed: int) -> dict:
    """Step 4: policy_node through the mapping drives the robot on the test episodes; its summary."""
    summary = workdir / "test_summary.json"
    policy = robot_node("policy_node", {"mapping_file": str(MAPPING), "checkpoint": str(checkpoint),
                                        "subscribe_model": "false"}, workdir / "test_policy.log")
    try:
        time.sleep(1.0)
        bridge = robot_node("gym_bridge_node", bridge_params(episodes, rate, seed, protocol.TEST, summary),
                            workdir / "test_robot.log")
        wait_bridge(bridge, episodes * 200, rate, workdir / "test_robot.log")
    finally:
        stop(policy)
    return json.loads(summary.read_text())


def interval(returns: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its normal 95% interval."""
    values = np.asarray(returns, dtype=float)
    half = 1.96 * values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return float(values.mean()), float(half)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50, help="behaviour episodes recorded (the data budget)")
    parser.add_argument("--test-episodes", type=int, default=50, help="test episodes of each path")
    parser.add_argument("--rate", type=float, default=50.0, help="robot ticks per second")
    parser.add_argument("--epsilon", type=float, default=0.2, help="the behaviour's random-action rate")
    parser.add_argument("--seed", type=int, default=0, help="run seed: reset states, behaviour, training")
    parser.add_argument("--steps", type=int, help="training updates of both paths (default: cq2l train's)")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="exit 1 if the robot path's mean test return is farther than this from the gym path's "
                        "(relative, raw return)")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--workdir", type=Path, help="logs, bags and checkpoints (default: a temporary folder)")
    parser.add_argument("--behaviour", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.behaviour:
        behaviour_node(args.epsilon, args.seed)
        return 0
    from cq2l_ros.checkpoint import Checkpoint, GreedyPolicy
    from cq2l_ros.data.bags import read_bag
    from cq2l_ros.evaluation import evaluate_policy

    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="robot_mountaincar_"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"logs in {workdir}")
    started = time.monotonic()
    log, recorded = record(workdir, args.episodes, args.rate, args.epsilon, args.seed)
    robot_data = workdir / "robot_transitions"
    counts = json.loads(cq2l("robot-transitions", str(log), "--mapping", str(MAPPING), "--env", ENV_ID,
                             "-o", str(robot_data), "--json", log=workdir / "robot_transitions.log"))
    robot_transitions = read_bag(robot_data).transitions
    # The gym path on the same data: the robot log's actions replayed on the task from the same
    # reset states; and, for how much another log of the same behaviour changes the result, the
    # behaviour played afresh on the task.
    actions = [[int(a) for a in robot_transitions.actions[lo:hi]] for lo, hi in robot_transitions.episode_bounds()]
    gym_bag, fresh_bag = workdir / "gym_data", workdir / "gym_fresh_data"
    gym_transitions, gym_returns = gym_episodes(gym_bag, actions, args.epsilon, args.seed)
    fresh_transitions, fresh_returns = gym_episodes(fresh_bag, args.episodes, args.epsilon, args.seed)
    record_wall = time.monotonic() - started

    # The trainings at once (the machine's two cores), the same flags.
    train = ["--env", ENV_ID, "--seed", str(args.seed), "--eval-every", "0", "--select", "none", "--quiet"]
    if args.steps:
        train += ["--steps", str(args.steps)]
    runs = {"robot": robot_data, "gym": gym_bag, "gym_fresh": fresh_bag}
    procs = {}
    for name, data in runs.items():
        log_file = workdir / f"train_{name}.log"
        procs[name] = (subprocess.Popen([sys.executable, "-m", "cq2l_ros", "train", str(data), *train,
                                         "--out", str(workdir / f"{name}_run")],
                                        stdout=log_file.open("w"), stderr=subprocess.STDOUT, cwd=ROOT), log_file)
    for name, (proc, log_file) in procs.items():
        if proc.wait() != 0:
            raise RuntimeError(f"cq2l train ({name}) exited {proc.returncode} (log: {log_file})")
    train_wall = time.monotonic() - started - record_wall

    checkpoints = {name: workdir / f"{name}_run" / "checkpoint.json" for name in runs}
    served = serve(workdir, checkpoints["robot"], args.test_episodes, args.rate, args.seed)

    def played(path: Path) -> list[float]:  # in one process, as the gym path evaluates
        policy = GreedyPolicy(Checkpoint.load(path))
        return evaluate_policy(lambda o: int(policy.act(np.asarray(o, np.float32).astype(float))), ENV_ID,
                               args.test_episodes, args.seed, protocol.TEST).returns

    gym_test, fresh_test, robot_direct = (played(checkpoints[n]) for n in ("gym", "gym_fresh", "robot"))
    robot_mean, robot_ci = interval(served["returns"])
    gym_mean, gym_ci = interval(gym_test)
    fresh_mean, fresh_ci = interval(fresh_test)
    results = {
        "env_id": ENV_ID, "episodes": args.episodes, "test_episodes": args.test_episodes, "rate_hz": args.rate,
        "epsilon": args.epsilon, "seed": args.seed, "workdir": str(workdir),
        "data": {"robot_transitions": len(robot_transitions), "gym_transitions": len(gym_transitions),
                 "same_steps": agreement(robot_transitions, gym_transitions),
                 "robot_behaviour_mean": float(np.mean(recorded["returns"])),
                 "robot_log_mean": float(np.mean(robot_transitions.episode_returns())),
                 "gym_mean": float(np.mean(gym_returns)),
                 "fresh_transitions": len(fresh_transitions), "fresh_behaviour_mean": float(np.mean(fresh_returns)),
                 "record_stale_command_ticks": recorded["stale_command_ticks"], "record_ticks": recorded["ticks"],
                 "terminated": counts["terminated"], "truncated": counts["truncated"],
                 "robot_log_episodes": counts["episodes"], "labels_from": counts["labels_from"]},
        "robot": {"returns": served["returns"], "mean_return": robot_mean, "ci95": robot_ci,
                  "stale_command_ticks": served["stale_command_ticks"], "ticks": served["ticks"],
                  "latency_p50_ms": served["latency_p50_ms"], "latency_p99_ms": served["latency_p99_ms"]},
        "robot_checkpoint_in_one_process": {"returns": robot_direct, "mean_return": interval(robot_direct)[0]},
        "gym": {"returns": gym_test, "mean_return": gym_mean, "ci95": gym_ci},
        "gym_fresh": {"returns": fresh_test, "mean_return": fresh_mean, "ci95": fresh_ci},
        "relative_raw": (robot_mean - gym_mean) / abs(gym_mean),
        "relative_normalised": (robot_mean - RANDOM_RETURN) / (gym_mean - RANDOM_RETURN) - 1.0,
        "fresh_relative_raw": (fresh_mean - gym_mean) / abs(gym_mean),
        "wall_s": {"record_and_data": record_wall, "train": train_wall, "total": time.monotonic() - started},
    }
    d = results["data"]
    print(f"data: robot log {d['robot_transitions']} transitions ({counts['episodes']} episodes, {d['terminated']} "
          f"terminal, {d['truncated']} truncated, labels from the {d['labels_from']} command, mean return "
          f"{d['robot_log_mean']:.1f}; the robot's own {d['robot_behaviour_mean']:.1f}), "
          f"{d['record_stale_command_ticks']} stale-command ticks of {d['record_ticks']}; gym path (its actions "
          f"replayed) {d['gym_transitions']} transitions, mean {d['gym_mean']:.1f}, the same step in both: "
          f"{d['same_steps']}; the behaviour afresh on the task: {d['fresh_transitions']} transitions, mean "
          f"{d['fresh_behaviour_mean']:.1f}")
    print(f"test ({args.test_episodes} episodes): robot path {robot_mean:.1f} +- {robot_ci:.1f} "
          f"(stale-command ticks {served['stale_command_ticks']} of {served['ticks']}); its checkpoint in one "
          f"process {results['robot_checkpoint_in_one_process']['mean_return']:.1f}; gym path {gym_mean:.1f} "
          f"+- {gym_ci:.1f}; gym path on the behaviour afresh {fresh_mean:.1f} +- {fresh_ci:.1f}")
    print(f"robot vs gym: {100 * results['relative_raw']:+.2f}% raw return, {100 * results['relative_normalised']:+.2f}% "
          f"normalised ((R + 200) / (gym + 200)); another log of the behaviour: "
          f"{100 * results['fresh_relative_raw']:+.2f}% raw; wall {results['wall_s']['total']:.0f} s")
    results["within_tolerance"] = abs(results["relative_raw"]) <= args.tolerance
    print(f"within {100 * args.tolerance:g}% of the gym path (raw return): "
          f"{'yes' if results['within_tolerance'] else 'no'}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0 if results["within_tolerance"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
