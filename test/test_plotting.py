"""cq2l plot and the plotting helpers: what is drawn is the run's data, and a missing
matplotlib or a bad folder is a one-line error."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import pytest

from cq2l_ros import plotting
from cq2l_ros.training import CurvePoint, write_curve_csv


def _run_cli(*argv: str) -> int:
    """``cq2l plot`` through its own parser and the cq2l error handling."""
    from cq2l_ros.cli import CliError

    parser = argparse.ArgumentParser(prog="cq2l")
    plotting.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["plot", *argv])
    try:
        return args.func(args)
    except CliError as err:
        print(f"cq2l plot: error: {err}", file=sys.stderr)
        return 2


def _make_run(tmp_path, with_selection: bool = True):
    run = tmp_path / "run"
    run.mkdir(parents=True)
    curve = [CurvePoint(s, 20.0 + s / 10, 3.0, 0.5, 0.1, 1.0, s / 100) for s in (100, 200, 300, 400)]
    write_curve_csv(run / "curve.csv", curve)
    if with_selection:
        report = {"criterion": "fqe", "candidates": [{"updates": 300, "score": 5.0}, {"updates": 400, "score": 7.5}],
                  "selected_updates": 400, "selected_score": 7.5}
        (run / "selection.json").write_text(json.dumps(report))
    return run


def test_read_curve_round_trips_the_training_csv(tmp_path):
    curve = plotting.read_curve(_make_run(tmp_path) / "curve.csv")
    np.testing.assert_array_equal(curve["step"], [100, 200, 300, 400])
    np.testing.assert_allclose(curve["mean_return"], [30, 40, 50, 60])


def test_mean_and_band_across_seeds():
    a = {"step": [0, 10, 20], "mean_return": [0.0, 2.0, 4.0]}
    b = {"step": [0, 10, 20, 30], "mean_return": [2.0, 4.0, 8.0, 9.0]}  # longer run: only shared steps count
    xs, mean, low, high = plotting.mean_and_band([a, b], band="std")
    np.testing.assert_array_equal(xs, [0, 10, 20])
    np.testing.assert_allclose(mean, [1.0, 3.0, 6.0])
    np.testing.assert_allclose(high - mean, np.std([[0, 2, 4], [2, 4, 8]], axis=0, ddof=1))
    _, _, ci_low, _ = plotting.mean_and_band([a, b], band="ci")
    np.testing.assert_allclose(mean - ci_low, 1.96 * (high - mean) / np.sqrt(2))
    with pytest.raises(plotting.PlotError, match="no column"):
        plotting.mean_and_band([{"step": [1]}])


def test_plot_run_draws_the_curve_and_the_offline_criterion(tmp_path):
    plt = pytest.importorskip("matplotlib.pyplot")
    run = _make_run(tmp_path)
    fig, ax = plt.subplots()
    artists = plotting.plot_run(ax, plotting.read_curve(run / "curve.csv"), plotting.read_selection(run))
    np.testing.assert_allclose(artists["curve"].get_ydata(), [30, 40, 50, 60])
    np.testing.assert_allclose(artists["criterion"].get_xdata(), [300, 400])
    np.testing.assert_allclose(artists["criterion"].get_ydata(), [5.0, 7.5])
    assert list(artists["selected"].get_xdata()) == [400]
    plt.close(fig)


def test_cq2l_plot_writes_curve_png(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    for with_selection in (True, False):
        run = _make_run(tmp_path / str(with_selection), with_selection)
        assert _run_cli(str(run)) == 0
        png = (run / "curve.png").read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 5000
    assert "wrote" in capsys.readouterr().out


def test_cq2l_plot_errors_are_one_line(tmp_path, capsys, monkeypatch):
    assert _run_cli(str(tmp_path)) == 2
    assert "no curve.csv" in capsys.readouterr().err
    run = _make_run(tmp_path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    assert _run_cli(str(run)) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install matplotlib" in err and len(err.splitlines()) == 1
    assert not (run / "curve.png").exists()


def test_study_helpers_draw_intervals_and_scatter():
    plt = pytest.importorskip("matplotlib.pyplot")
    fig, (left, right) = plt.subplots(1, 2)
    bars = plotting.plot_intervals(left, ["cq2l", "bc"], [190.0, 150.0], [180.0, 120.0], [195.0, 170.0], reference=195)
    np.testing.assert_allclose(bars.lines[0].get_xdata(), [190.0, 150.0])
    rows = {t.get_text(): y for t, y in zip(left.get_yticklabels(), left.get_yticks())}
    assert rows["cq2l"] > rows["bc"]  # the first label on top
    points = plotting.plot_scatter(right, [1.0, 2.0], [10.0, 30.0], "fqe", annotate="rho 1.00")
    np.testing.assert_allclose(points.get_offsets(), [[1, 10], [2, 30]])
    assert points.get_label() == "fqe rho 1.00"
    line = plotting.plot_curves(right, [{"step": [0, 1], "mean_return": [1.0, 3.0]},
                                        {"step": [0, 1], "mean_return": [3.0, 5.0]}], label="cq2l")
    np.testing.assert_allclose(line.get_ydata(), [2.0, 4.0])
    plt.close(fig)
