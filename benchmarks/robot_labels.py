"""Wrong action labels of a robot log over real DDS, on a loaded machine, at 50 Hz and 200 Hz.

    python benchmarks/robot_labels.py [--rates 50 200] [--seconds 20] [--hogs 1] [--json FILE]

For each rate, in their own processes: the package's simulated CartPole robot (gym_bridge_node,
robot interface, which reports the push each tick applied as the cart's effort), an
epsilon-random PD controller (epsilon 0.5, one Float64 answer per state, run from this file) and
bag_recorder_node recording ``joint_states``, ``cmd`` and ``episode``, with ``--hogs`` busy loops
(``nice -n 10``) beside them. The log is turned into transitions through
``config/robot_cartpole.yaml`` twice: labels from the command topic alone (zero-order hold on the
state stamps) and labels from the applied effort. Each label is checked against CartPole's own
physics: the transition's state is stepped with each action and the one that reproduces the
next state is the truth; a transition neither action reproduces is a reset jump or a lost step
(``not_one_step``, should be 0).

Printed per rate: transitions, the wrong-label rate of each source, the log's ambiguity counts
(windows without command, with several, commands near a tick, late ticks, resets flagged),
terminals and truncations, and the wall time.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(101 + os.getpid() % 50))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

from rig_driver import replayed_actions  # noqa: E402
from stress_common import stop_process as stop  # noqa: E402

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()

import numpy as np  # noqa: E402

MAPPING = ROOT / "config" / "robot_cartpole.yaml"
EPSILON = 0.5


def controller(seed: int) -> None:
    """The epsilon-random PD controller node (``--controller``): one push per joint state."""
    import rclpy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from cq2l_ros.nodes.robot_io import COMMAND_QOS

    rclpy.init()
    node = rclpy.create_node("epsilon_pd")
    rng = np.random.default_rng(seed)
    pub = node.create_publisher(Float64, "cmd", COMMAND_QOS)

    def answer(msg: JointState) -> None:
        if pub.get_subscription_count() < 2:  # the robot and the recorder
            return
        x, theta = msg.position[0], msg.position[1]
        x_dot, theta_dot = msg.velocity[0], msg.velocity[1]
        push = 1.0 if theta + 0.5 * theta_dot + 0.05 * x_dot + 0.01 * x > 0 else -1.0
        pub.publish(Float64(data=float(rng.choice([-1.0, 1.0])) if rng.random() < EPSILON else push))

    node.create_subscription(JointState, "joint_states", answer, COMMAND_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def start(args: list[str], log: Path, nice: int = 0) -> subprocess.Popen:
    prefix = ["nice", "-n", str(nice)] if nice else []
    return subprocess.Popen([*prefix, sys.executable, *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, cwd=ROOT)





def record(rate: float, seconds: float, workdir: Path, seed: int) -> Path:
    """Record the robot at ``rate`` for about ``seconds`` of play; the bag."""
    bag = workdir / f"log_{rate:g}hz"
    episodes = max(2, int(seconds * rate / 60))  # about 60 steps per episode at epsilon 0.5
    rec = start(["-m", "cq2l_ros.nodes.bag_recorder_node", "--ros-args", "-p", f"output:={bag}",
                 "-p", "topics:=[joint_states,cmd,episode]"], workdir / f"recorder_{rate:g}.log")
    robot = start(["-m", "cq2l_ros.nodes.gym_bridge_node", "--ros-args", "-p", "interface:=robot",
                   "-p", f"episodes:={episodes}", "-p", f"rate_hz:={rate}", "-p", f"seed:={seed}",
                   "-p", "publish_transitions:=false", "-p", "startup_timeout:=120.0"], workdir / f"robot_{rate:g}.log")
    pd = None
    try:
        log = workdir / f"recorder_{rate:g}.log"
        deadline = time.monotonic() + 60
        while not all(f"recording /{t} (" in log.read_text() for t in ("joint_states", "episode")):
            if time.monotonic() > deadline or rec.poll() is not None or robot.poll() is not None:
                raise RuntimeError(f"the recorder did not subscribe (log: {log})")
            time.sleep(0.1)
        pd = start([__file__, "--controller", "--seed", str(seed)], workdir / f"controller_{rate:g}.log")
        robot.wait(seconds * 6 + 120)
        time.sleep(0.5)
    finally:
        code = stop(rec)
        for proc in (pd, robot):
            if proc is not None:
                stop(proc)
    if code != 0 or not bag.exists():
        raise RuntimeError(f"the recorder exited {code} (log: {workdir / f'recorder_{rate:g}.log'})")
    return bag


def measure(bag: Path) -> dict:
    """Labels from the command topic and from the applied effort, each against the physics."""
    from cq2l_ros.robot.mapping import RobotMapping
    from cq2l_ros.robot.transitions import read_robot_bag

    applied_mapping = RobotMapping.from_yaml(MAPPING)
    source = copy.deepcopy(applied_mapping.to_dict())
    del source["command"]["applied"]
    row: dict = {}
    for name, mapping in (("command_topic", RobotMapping.from_dict(source)), ("applied", applied_mapping)):
        transitions, summary = read_robot_bag(bag, mapping)
        truth = replayed_actions(transitions)
        one_step = truth >= 0
        wrong = int(np.sum(truth[one_step] != transitions.actions[one_step]))
        row[name] = {"transitions": len(transitions), "wrong": wrong,
                     "wrong_rate": wrong / max(1, int(one_step.sum())), "not_one_step": int((~one_step).sum()),
                     "summary": summary.to_dict()}
    return row


def main() -> int:
    """Record at each rate beside the hogs, then measure; print (and optionally write) the figures."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0], help="robot tick rates (Hz)")
    parser.add_argument("--seconds", type=float, default=20.0, help="about this much play per rate")
    parser.add_argument("--hogs", type=int, default=1, help="busy-loop processes beside the robot (nice 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--workdir", type=Path, help="logs and bags (default: a temporary folder)")
    parser.add_argument("--controller", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.controller:
        controller(args.seed)
        return 0
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="robot_labels_"))
    workdir.mkdir(parents=True, exist_ok=True)
    hogs = [subprocess.Popen(["nice", "-n", "10", sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    results: dict = {"hogs": args.hogs, "seconds": args.seconds, "workdir": str(workdir), "rates": {}}
    try:
        bags = {}
        for rate in args.rates:
            started = time.monotonic()
            bags[rate] = (record(rate, args.seconds, workdir, args.seed), time.monotonic() - started)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    print(f"{args.hogs} CPU hog(s) at nice 10 while recording; logs in {workdir}")
    for rate, (bag, wall) in bags.items():
        row = measure(bag)
        row["wall_s"] = wall
        results["rates"][f"{rate:g}"] = row
        cmd, app = row["command_topic"], row["applied"]
        s = cmd["summary"]
        print(f"{rate:g} Hz: {cmd['transitions']} transitions; wrong labels: command topic {cmd['wrong']} "
              f"({100 * cmd['wrong_rate']:.2f} %), applied effort {app['wrong']} ({100 * app['wrong_rate']:.2f} %); "
              f"not one step: {cmd['not_one_step']} / {app['not_one_step']}; windows without command "
              f"{s['windows_without_command']}, with several {s['windows_with_several']}, commands near a tick "
              f"{s['commands_near_tick']}, late ticks {s['gaps']}, resets flagged {s['resets']}; "
              f"{s['terminated']} terminal, {s['truncated']} truncated ({wall:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
