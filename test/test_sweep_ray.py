"""`cq2l sweep --ray` on a local Ray instance: the same member folders as the local pool.

Ray is a heavy optional extra: `make test-ray` installs it and runs this file; the default
test run skips it and says why.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_bags import make_transitions  # noqa: I001
from test_sweep import COMMON, ROUNDING, params

from cq2l_ros.cli import main
from cq2l_ros.data.bags import write_bag

pytest.importorskip("ray", reason="Ray is not installed (an optional extra: `make test-ray` installs it and runs this)")


def test_ray_sweep_equals_the_local_pool(tmp_path, capsys):
    bag = str(write_bag(tmp_path / "bag", make_transitions(200)))
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    base = ["sweep", bag, *COMMON, "--seeds", "0:2", "--alpha", "0.1,1", "--jobs", "2", "--json", "--quiet"]
    assert main([*base, "--out", str(local)]) == 0
    capsys.readouterr()
    assert main([*base, "--out", str(on_ray), "--ray"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ok"] == 4 and summary["failed"] == 0
    for name in summary["final_mean_return"]:
        want, got = params(local / name / "checkpoint.json"), params(on_ray / name / "checkpoint.json")
        assert all(np.allclose(want[k], got[k], rtol=0, atol=ROUNDING) for k in want)  # other processes
