"""benchmarks/robot_acceptance.py --quick end to end: the robot guide's path on the rig driver over real DDS.

Asserts the artefacts each step leaves (the recorded log, the transitions bag, the checkpoint, the
driver's own accounts, the CSV) and that `cq2l info` on the transitions reports the episodes,
returns, terminals and truncations the driver itself counted; not the score (a smoke run trains
100 updates).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_quick_acceptance_run_leaves_every_artefact_and_info_agrees_with_the_driver(tmp_path):
    began = time.monotonic()
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "robot_acceptance.py"), "--quick",
                           "--workdir", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=600,
                          check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert time.monotonic() - began < 180
    rep = tmp_path / "rep0"
    for artefact in ("log/metadata.yaml", "transitions/metadata.yaml", "run/checkpoint.json", "log_truth.json",
                     "test_truth.json"):
        assert (rep / artefact).exists(), artefact
    truth = json.loads((rep / "log_truth.json").read_text())
    info = json.loads((rep / "info.log").read_text())
    assert len(truth["returns"]) == 4 == info["episodes"]
    assert info["mean_return"] == pytest.approx(np.mean(truth["returns"]), abs=1e-9)
    assert info["max_return"] == max(truth["returns"])
    assert (info["terminated"], info["truncated"]) == (truth["failures"], truth["truncations"])
    built = json.loads((rep / "robot_transitions.log").read_text())
    assert built["transitions"] == info["transitions"] == sum(truth["returns"])
    assert built["resets"] == 4
    rows = list(csv.DictReader((tmp_path / "robot_acceptance.csv").open()))
    assert len(rows) == 1 and rows[0]["agree"] == "1" and rows[0]["test_episodes"] == "2"
    assert 0 <= float(rows[0]["not_greedy_pct"]) <= 100 and 1 <= float(rows[0]["reference_mean"]) <= 200
    assert int(rows[0]["labels_compared"]) == built["transitions"]  # every label checked against the driver's
    assert len(json.loads((rep / "test_truth.json").read_text())["returns"]) == 2
    assert "test_mean" in proc.stdout and "agree" in proc.stdout
