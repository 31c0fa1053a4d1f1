"""Action labels over real DDS: robots in their own processes, the package's recorder, `cq2l robot-transitions`.

- A cart-pole driver nobody here wrote (test/rig_driver.py: its own joint names and topics, a
  Float64 force under zero-order hold, Float32 reward and Bool end every step, resets that never
  publish the failed state) and an epsilon-PD controller, recorded by bag_recorder_node: labels
  against the force the driver logged as applied, terminals against its failures.
- The package's simulated robot (gym_bridge_node, robot interface) reporting what it applied as
  the cart's effort, checked against CartPole's physics replayed from each logged state.
"""

from __future__ import annotations

import copy
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rig_driver import MAPPING, key, replayed_actions, wrong_labels

from cq2l_ros.robot.mapping import RobotMapping
from cq2l_ros.robot.transitions import read_robot_bag

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, cwd=ROOT)


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def recorder(bag: Path, topics: list[str], log: Path) -> subprocess.Popen:
    return start(["-m", "cq2l_ros.nodes.bag_recorder_node", "--ros-args", "-p", f"output:={bag}",
                  "-p", f"topics:=[{','.join(topics)}]"], log)


def wait_for(condition, timeout: float, what: str, procs=()) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        for proc in procs:
            assert proc.poll() is None, f"{what}: a process ended early ({proc.args})"
        assert time.monotonic() < deadline, f"{what}: not within {timeout}s"
        time.sleep(0.1)


def wait_subscribed(log: Path, topics: list[str], timeout: float = 30.0) -> None:
    wait_for(lambda: all(f"recording {t} (" in log.read_text() for t in topics), timeout, "recorder subscribed")


def record_rig(tmp_path: Path, rate_hz: float, episodes: int, echo: bool) -> tuple[Path, dict]:
    """The rig driver and its controller in their own processes, recorded by bag_recorder_node."""
    truth_file, bag = tmp_path / "truth.json", tmp_path / "log"
    topics = ["/rig/state", "/rig/force", "/rig/score", "/rig/finished"] + (["/rig/applied"] if echo else [])
    rec = recorder(bag, topics, tmp_path / "recorder.log")
    driver = start([str(HERE / "rig_driver.py"), "driver", "--rate", str(rate_hz), "--episodes", str(episodes),
                    "--truth", str(truth_file), "--seed", "1"] + (["--echo"] if echo else []), tmp_path / "driver.log")
    controller = None
    try:
        wait_for(lambda: "recording /rig/state (" in (tmp_path / "recorder.log").read_text(), 30, "state recorded",
                 [rec, driver])
        wait_subscribed(tmp_path / "recorder.log", [t for t in topics if t != "/rig/force"])
        controller = start([str(HERE / "rig_driver.py"), "controller", "--seed", "2", "--epsilon", "0.6",
                            "--subscribers", "2"],
                           tmp_path / "controller.log")
        wait_for(truth_file.exists, 180, "episodes played", [rec, driver, controller])
        time.sleep(0.5)
    finally:
        code = stop(rec)
        for proc in (controller, driver):
            if proc is not None:
                stop(proc)
    assert code == 0, (tmp_path / "recorder.log").read_text()[-2000:]
    return bag, json.loads(truth_file.read_text())


def check_episodes(transitions, summary, truth: dict, episodes: int) -> None:
    """Terminals are the driver's failures, every reset is flagged, returns are the driver's."""
    assert (summary.terminated, summary.truncated) == (truth["failures"], truth["truncations"])
    assert summary.resets == episodes and summary.unobserved_next == episodes
    np.testing.assert_allclose(transitions.episode_returns(), truth["returns"])


def test_a_foreign_driver_recorded_over_dds_is_labelled_as_it_applied(tmp_path):
    """50 Hz, the command topic under zero-order hold: labels as the driver applied them.

    A log read from the command topic alone cannot be exact on a loaded machine: a command the
    recorder received before a tick may reach a preempted driver after it (the label benchmark
    measures 0.67 % then; only an applied-command source is exact, see the 200 Hz test). What
    must hold on any machine: at most 0.5 % wrong, or, beyond that, no more wrong labels than
    the windows the log itself reports as ambiguous (no command, several, one near the tick).
    """
    bag, truth = record_rig(tmp_path, 50.0, 8, echo=False)
    transitions, summary = read_robot_bag(bag, RobotMapping.from_dict(MAPPING))
    wrong, compared = wrong_labels(transitions, {key(s): a for s, a in truth["truth"]})
    assert compared == len(transitions) >= truth["ticks"] - 5
    ambiguous = summary.windows_without_command + summary.windows_with_several + summary.commands_near_tick
    assert wrong <= max(0.005 * compared, ambiguous), summary.ambiguity_line()
    check_episodes(transitions, summary, truth, 8)


def test_a_foreign_drivers_echo_of_the_applied_force_labels_exactly_at_200_hz(tmp_path):
    """200 Hz with an echo of the applied force: exact labels, and the count of labels the command
    topic alone would give otherwise is the command topic's own wrong-label count.
    """
    bag, truth = record_rig(tmp_path, 200.0, 20, echo=True)
    ground = {key(s): a for s, a in truth["truth"]}
    mapping = copy.deepcopy(MAPPING)
    mapping["command"]["applied"] = {"topic": "/rig/applied", "type": "std_msgs/msg/Float64"}
    transitions, summary = read_robot_bag(bag, RobotMapping.from_dict(mapping))
    assert summary.labels_from == "applied" and summary.applied_missing == 0
    assert wrong_labels(transitions, ground) == (0, len(transitions)) and len(transitions) >= truth["ticks"] - 5
    check_episodes(transitions, summary, truth, 20)
    commanded, _ = read_robot_bag(bag, RobotMapping.from_dict(MAPPING))
    assert wrong_labels(commanded, ground)[0] == summary.label_disagreements



def test_the_simulated_robot_reports_what_it_applied_even_behind_a_slow_link(graph, tmp_path):
    """A command held back 6-14 ms inside the robot at 100 Hz: the cmd topic's timing no longer says
    which tick applied it, the robot's effort does; CartPole's physics replayed from each logged state
    agrees with every effort label.
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from cq2l_ros.nodes.robot_io import COMMAND_QOS

    bag = tmp_path / "log"
    rec = recorder(bag, ["joint_states", "cmd", "episode"], tmp_path / "recorder.log")
    bridge = start(["-m", "cq2l_ros.nodes.gym_bridge_node", "--ros-args", "-p", "interface:=robot",
                    "-p", "episodes:=6", "-p", "rate_hz:=100.0", "-p", "command_latency:=0.006",
                    "-p", "command_jitter:=0.008", "-p", "publish_transitions:=false"], tmp_path / "bridge.log")
    rng = np.random.default_rng(0)
    node = graph.node("epsilon_pd")
    pub = node.create_publisher(Float64, "cmd", COMMAND_QOS)

    def answer(msg: JointState) -> None:
        x, theta = msg.position
        x_dot, theta_dot = msg.velocity
        push = 1.0 if theta + 0.5 * theta_dot + 0.05 * x_dot > 0 else -1.0
        pub.publish(Float64(data=float(rng.choice([-1.0, 1.0])) if rng.random() < 0.5 else push))

    node.create_subscription(JointState, "joint_states", answer, COMMAND_QOS)
    try:
        wait_subscribed(tmp_path / "recorder.log", ["/joint_states", "/episode"])
        assert graph.spin_until(lambda: bridge.poll() is not None, 120), "the bridge did not finish"
        graph.spin_for(0.3)
    finally:
        code = stop(rec)
        stop(bridge)
    assert code == 0 and bridge.returncode == 0, (tmp_path / "bridge.log").read_text()[-2000:]
    mapping = RobotMapping.from_yaml(ROOT / "config" / "robot_cartpole.yaml")
    applied, summary = read_robot_bag(bag, mapping)
    assert summary.labels_from == "applied" and summary.applied_missing == 0
    physics = replayed_actions(applied)
    assert np.all(physics >= 0)  # every transition is one step of the task: no reset jump among them
    assert np.array_equal(physics, applied.actions)
    # 6 episodes: 5 resets inside the log (and the latched first episode number, if it came after a state).
    assert summary.resets in (5, 6) and summary.terminated + summary.truncated >= 5
    # The command topic alone, behind this link: labels differ where the delay crossed a tick.
    source = copy.deepcopy(mapping.to_dict())
    del source["command"]["applied"]
    commanded, _ = read_robot_bag(bag, RobotMapping.from_dict(source))
    assert summary.label_disagreements > 0.05 * len(applied)
    assert np.mean(replayed_actions(commanded) != commanded.actions) > 0.05
