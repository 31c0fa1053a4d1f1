"""Ctrl-C during training is an interrupt, wherever it lands, in the CLI and in a node.

With the compiled backend most of an update runs inside numba; a SIGINT that lands there
surfaces as ``SystemError("... returned a result with an exception set")`` with the
``KeyboardInterrupt`` as its cause. It must still end the run as an interrupt, not as a crash.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from test_bags import make_transitions

from cq2l_ros.cli import main
from cq2l_ros.data.bags import write_bag
from cq2l_ros.quantum.backend import raised_by_interrupt


def default_sigint() -> None:
    """A child's SIGINT as at an interactive prompt: a process started with SIGINT ignored
    (e.g. under some test runners) would otherwise inherit that and never see Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_after(proc: subprocess.Popen, stream, text: str, delay: float, group: bool = False,
                    before_signal=None) -> tuple[str, str]:
    """Read ``stream`` until ``text`` shows (a cold compile may take a while), wait ``delay``,
    send SIGINT and collect the output; the child never outlives the test. With ``group`` (a
    child started in a session of its own) SIGINT goes to its whole process group, as a
    terminal's Ctrl-C does, its workers included. ``before_signal()``, if given, runs just
    before the signal is sent (to note what was done by then).
    """
    start, seen = time.monotonic(), ""
    while text not in seen and time.monotonic() - start < 600 and proc.poll() is None:
        seen += stream.read(1)
    time.sleep(delay)
    if before_signal is not None:
        before_signal()
    if group:
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=60)
    finally:
        if group:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # the group this test started, workers included
            except ProcessLookupError:
                pass
        proc.kill()


def kernel_interrupt() -> SystemError:
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise SystemError("CPUDispatcher(<function q_update_forward>) returned a result with an exception set") \
                from interrupt
    except SystemError as err:
        return err


def test_only_an_interrupt_inside_a_kernel_counts_as_one():
    assert raised_by_interrupt(kernel_interrupt())
    try:
        raise SystemError("outer frame") from kernel_interrupt()
    except SystemError as nested:  # one SystemError per compiled frame unwound
        assert raised_by_interrupt(nested)
    assert not raised_by_interrupt(SystemError("something else"))
    assert not raised_by_interrupt(KeyboardInterrupt())


def test_cli_reports_an_interrupt_inside_a_kernel_as_interrupted(monkeypatch, tmp_path, capsys):
    import cq2l_ros.cli as cli

    def interrupted(_args):
        raise kernel_interrupt()

    monkeypatch.setattr(cli, "cmd_info", interrupted)
    bag = write_bag(tmp_path / "bag", make_transitions(20))
    assert main(["info", str(bag)]) == 130
    assert capsys.readouterr().err.strip() == "cq2l info: interrupted"


@pytest.mark.parametrize("attempt", range(3))
def test_sigint_during_training_ends_cq2l_train_as_an_interrupt(tmp_path, attempt):
    bag = write_bag(tmp_path / "bag", make_transitions(400))
    proc = subprocess.Popen([sys.executable, "-m", "cq2l_ros", "train", str(bag), "--env", "CartPole-v0", "--steps",
                             "10000000", "--select", "none", "--eval-every", "10000000", "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                            preexec_fn=default_sigint)
    # Wait until updates run (the progress bar shows on stderr), then interrupt mid-training.
    _, err = interrupt_after(proc, proc.stderr, "train cq2l", 0.3 + 0.37 * attempt)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and err.strip().endswith("cq2l train: interrupted")


@pytest.mark.parametrize("attempt", range(2))
def test_sigint_during_training_stops_trainer_node_cleanly(tmp_path, attempt):
    bag = write_bag(tmp_path / "bag", make_transitions(400))
    proc = subprocess.Popen([sys.executable, "-m", "cq2l_ros.nodes.trainer_node", "--ros-args", "-p",
                             f"bags:=['{bag}']", "-p", "min_transitions:=100", "-p", "max_updates:=0",
                             "-p", "subscribe:=false"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL,
                            preexec_fn=default_sigint)
    out, _ = interrupt_after(proc, proc.stdout, "trainer ready", 1.0 + 0.43 * attempt)  # well inside training
    assert proc.returncode == 0, out[-2000:]
    assert "Traceback" not in out


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_sigint_during_cq2l_reproduce_ends_it_as_an_interrupt(tmp_path, jobs):
    # The study runs `cq2l train` in its own process (or its workers'), which reports Ctrl-C as
    # exit code 130: the study must end as interrupted too, not with a failed-run traceback.
    bag = write_bag(tmp_path / "bag", make_transitions(400))
    proc = subprocess.Popen([sys.executable, "-m", "cq2l_ros", "reproduce", "--quick", "--bag", str(bag),
                             "--workdir", str(tmp_path / "work"), "--jobs", jobs, "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                            preexec_fn=default_sigint, start_new_session=True)
    # Ctrl-C reaches the workers too; the runs not started yet are dropped, not run to the end first.
    # Sent once the first run is done: the kernels are compiled by then (a KeyboardInterrupt that
    # lands in llvmlite's finalizers while numba compiles is swallowed there, "Exception ignored").
    finished = tmp_path / "work"
    done_at_signal = []
    _, err = interrupt_after(proc, proc.stderr, "[1/8]", 0.5, group=True,
                             before_signal=lambda: done_at_signal.append(len(list(finished.glob("**/run.json")))))
    assert proc.returncode == 130, err[-2000:]
    # (A worker stopped inside numba's compiler may print llvmlite's "Exception ignored" note.)
    assert "RuntimeError" not in err and "failed (exit code" not in err, err[-2000:]
    assert err.strip().endswith("cq2l reproduce: interrupted")
    # Only the runs done when Ctrl-C came, and what each worker had under way (a vectorised group
    # ends two runs at once), ended; nothing started after it (a loaded machine may end more
    # before the signal lands: they are counted then), and the part never ran to its end.
    ended = len(list(finished.glob("**/run.json")))
    assert ended <= done_at_signal[0] + 2 * int(jobs) and ended < 8


# Ctrl-C while numba compiles or loads a kernel lands inside an ``exec`` of generated source:
# CPython then marks the interrupt unhandled although the caller catches it, and a process
# started as ``python -m`` ends by raising SIGINT again after a normal shutdown. Both entry points
# must keep their exit code.
NODE_INTERRUPTED_IN_EXEC = """
import rclpy.node
from cq2l_ros.nodes.common import run

class Node(rclpy.node.Node):
    def __init__(self):
        super().__init__("interrupted_in_exec")
        self.create_timer(0.01, lambda: exec("raise KeyboardInterrupt"))

raise SystemExit(run(Node, ["interrupted_in_exec"]))
"""

CLI_INTERRUPTED_IN_EXEC = """
import cq2l_ros.cli as cli

cli.cmd_info = lambda args: exec("raise KeyboardInterrupt")
raise SystemExit(cli.main(["info", "x"]))
"""


@pytest.mark.parametrize("script, code, message", [(NODE_INTERRUPTED_IN_EXEC, 0, ""),
                                                   (CLI_INTERRUPTED_IN_EXEC, 130, "cq2l info: interrupted")])
def test_an_interrupt_caught_from_generated_code_keeps_the_exit_code(tmp_path, script, code, message):
    (tmp_path / "interrupted_in_exec.py").write_text(script)
    proc = subprocess.run([sys.executable, "-m", "interrupted_in_exec"], capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL, preexec_fn=default_sigint, cwd=tmp_path)
    assert proc.returncode == code, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and proc.stderr.strip().endswith(message)

