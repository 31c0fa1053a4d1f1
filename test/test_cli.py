"""The cq2l command: exit codes, one-line errors, and the train -> evaluate path."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from test_bags import make_transitions

from cq2l_ros.checkpoint import Checkpoint
from cq2l_ros.cli import main
from cq2l_ros.data.bags import write_bag


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cq2l_ros.cli", *args], capture_output=True, text=True, timeout=300)


def test_help_for_every_command():
    for command in ("collect", "info", "train", "sweep", "evaluate", "bench", "demo", "warmup", "plot", "reproduce",
                    "robot-transitions", "export", "import-minari", "export-minari", "ensemble"):
        result = run_cli(command, "--help")
        assert result.returncode == 0 and "usage: cq2l " + command in result.stdout


def test_warmup_reports_each_compiled_step(capsys):
    from cq2l_ros.quantum.backend import selected_backend

    assert main(["warmup"]) == 0
    out = capsys.readouterr().out
    if selected_backend() == "numba":
        assert "update (double Q)" in out and "stacked update" in out
    else:
        assert "nothing to compile" in out


def test_bad_bag_is_a_one_line_error_with_exit_2(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", make_transitions(50))
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:200])
    assert main(["train", str(bag), "--env", "CartPole-v0", "--steps", "10", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cq2l train: error:") and str(bag) in err and "\n" not in err
    assert main(["info", str(tmp_path / "missing")]) == 2
    assert "no such bag" in capsys.readouterr().err
    wide = write_bag(tmp_path / "wide", make_transitions(20, obs_dim=6))
    assert main(["train", str(wide), "--env", "CartPole-v0", "--out", str(tmp_path / "o2")]) == 2
    assert "obs_dim 4" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "none.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_collect_train_evaluate(tmp_path, capsys):
    bag = tmp_path / "data"
    assert main(["collect", "--env", "CartPole-v0", "--steps", "300", "--policy", "random", "--seed", "3",
                 "--storage", "sqlite3", "--out", str(bag), "--json", "--quiet"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["steps"] == 300 and meta["storage"] == "sqlite3" and meta["seed"] == 3
    out = tmp_path / "run"
    assert main(["train", str(bag), "--steps", "40", "--eval-every", "20", "--eval-episodes", "2", "--out", str(out),
                 "--episodes", "5", "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["updates"] == 40 and summary["env_id"] == "CartPole-v0"
    assert "first 5 episodes" in summary["dataset"]
    lines = (out / "curve.csv").read_text().splitlines()
    assert lines[0].startswith("step,mean_return") and [ln.split(",")[0] for ln in lines[1:]] == ["20", "40"]
    # Resume to 60 updates (the schedule that ended at 40 is re-planned to end at 60; a flag
    # given on resume is applied and reported), then evaluate the checkpoint.
    at_40 = Checkpoint.load(out / "checkpoint.json")
    assert main(["train", str(bag), "--steps", "60", "--eval-every", "20", "--eval-episodes", "2", "--out", str(out),
                 "--resume", "--alpha", "1.0", "--json", "--quiet"]) == 0
    captured = capsys.readouterr()
    resumed = json.loads(captured.out)
    assert resumed["updates"] == 60 and resumed["alpha"] == 1.0
    assert resumed["changed_on_resume"] == ["alpha 0.25 -> 1.0", "schedule_steps 40 -> 60"]
    assert "cq2l train: resume: alpha 0.25 -> 1.0" in captured.err
    at_60 = Checkpoint.load(out / "checkpoint.json")
    assert at_60.training_state["config"]["alpha"] == 1.0
    assert at_60.training_state["config"]["schedule_steps"] == 60
    for name, params in at_40.networks.items():
        assert any(np.max(np.abs(at_60.networks[name][k] - v)) > 1e-6 for k, v in params.items()), name
    # A setting fixed at the start is refused in one line.
    assert main(["train", str(bag), "--steps", "80", "--out", str(out), "--resume", "--encoding", "arctan",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "cq2l train: error: cannot resume: cannot change encoding on resume ('linear' in the checkpoint, " \
        "'arctan' asked)"
    assert main(["evaluate", str(out / "checkpoint.json"), "--episodes", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["returns"]) == 2 and np.isfinite(result["mean_return"])


def test_energy_behaviour_reaches_the_mountaincar_goal():
    from cq2l_ros.behavior import collect_dataset

    data, meta = collect_dataset("MountainCar-v0", 2000, "energy", seed=0)
    returns = data.episode_returns()
    assert meta["episodes"] >= 5 and np.max(returns[:-1]) > -200  # some episode reached the goal


def quantum_checkpoint(path) -> bytes:
    """A fresh CartPole CQ2L checkpoint (policy networks A and B) saved at ``path``; its bytes."""
    from cq2l_ros.learners import Learner, make_config

    Learner(make_config()).checkpoint().save(path)
    return path.read_bytes()


def test_export_never_writes_over_the_checkpoint_it_reads(tmp_path, capsys):
    ckpt = tmp_path / "checkpoint.json"
    saved = quantum_checkpoint(ckpt)
    # The sidecar of checkpoint.qasm is checkpoint.json: the input itself.
    assert main(["export", str(ckpt), "--qasm", str(tmp_path / "checkpoint.qasm")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cq2l export: error: the sidecar") and "would replace the input" in err and "\n" not in err
    (tmp_path / "alias.json").symlink_to(ckpt)  # the same file under another name
    assert main(["export", str(tmp_path / "alias.json"), "--qasm", str(tmp_path / "sub" / ".." / "checkpoint.qasm")]) == 2
    assert "would replace the input" in capsys.readouterr().err
    assert main(["export", str(ckpt), "--qasm", str(tmp_path / "alias.qasm")]) == 2
    assert "would replace the input" in capsys.readouterr().err
    assert ckpt.read_bytes() == saved and sorted(p.name for p in tmp_path.iterdir()) == ["alias.json", "checkpoint.json"]
    # Names of their own: the programs p.A.qasm, p.B.qasm and the sidecar p.json.
    assert main(["export", str(ckpt), "--qasm", str(tmp_path / "p.qasm"), "--json"]) == 0
    written = json.loads(capsys.readouterr().out)["written"]
    assert [p.rsplit("/", 1)[1] for p in written] == ["p.A.qasm", "p.B.qasm", "p.json"]
    assert ckpt.read_bytes() == saved


def test_ensemble_never_writes_over_a_member(tmp_path, capsys):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    saved = quantum_checkpoint(first)
    quantum_checkpoint(second)
    assert main(["ensemble", str(first), str(second), "--out", str(first)]) == 2
    assert "would replace the member" in capsys.readouterr().err
    assert first.read_bytes() == saved
