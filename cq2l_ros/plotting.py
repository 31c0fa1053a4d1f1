"""Figures: one run's learning curve (``cq2l plot RUN_DIR``) and the drawing helpers a study's
figures are made of (curves with a band across seeds, interval estimates, criterion scatter).

matplotlib is an optional extra (``pip install matplotlib``, or the package's ``study`` extra);
every function that draws gets it through ``pyplot()``, which says so in one line when it is
missing. Reading runs (``read_curve``, ``read_selection``) needs only the standard library and numpy.

A *frame* is anything indexable by column name that gives a sequence: a dict of arrays (what
``read_curve`` returns) or a pandas DataFrame.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cq2l_ros.fileio import InputFileError, read_text_bounded, shorten

#: Files of a ``cq2l train`` run folder that ``cq2l plot`` reads, and the figure it writes.
CURVE_NAME = "curve.csv"
SELECTION_NAME = "selection.json"
FIGURE_NAME = "curve.png"
#: Largest run file ``cq2l plot`` reads (a curve row is under 100 bytes: room for 600,000 evaluations).
MAX_RUN_FILE_BYTES = 64 << 20

MISSING_MATPLOTLIB = "plotting needs matplotlib: pip install matplotlib (or the package's study extra)"

Frame = Mapping[str, Sequence[float]]


class PlotError(ValueError):
    """A run folder that cannot be plotted, or no matplotlib; the message is one line."""


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend; ``PlotError`` if matplotlib is missing."""
    try:
        import matplotlib
    except ImportError:
        raise PlotError(MISSING_MATPLOTLIB) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_curve(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A ``curve.csv`` (``training.write_curve_csv``) as a frame: column name -> float array."""
    path = Path(path)
    try:
        rows = list(csv.DictReader(io.StringIO(read_text_bounded(path, MAX_RUN_FILE_BYTES, "a learning curve"),
                                               newline="")))
    except InputFileError as err:
        raise PlotError(str(err)) from None
    except csv.Error as err:
        raise PlotError(f"{path}: not a learning curve: {shorten(str(err))}") from None
    if not rows:
        raise PlotError(f"{path}: no curve points")
    try:
        return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]}
    except (TypeError, ValueError) as err:
        raise PlotError(f"{path}: not a learning curve: {err}") from None


def read_selection(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The run's ``selection.json`` (``cq2l train --select``), or None if it has none."""
    path = Path(run_dir) / SELECTION_NAME
    if not path.exists():
        return None
    try:
        report = json.loads(read_text_bounded(path, MAX_RUN_FILE_BYTES, "a selection report"))
        if not isinstance(report, dict) or not isinstance(report.get("candidates"), list):
            raise ValueError("no candidates")
    except InputFileError as err:
        raise PlotError(str(err)) from None
    except (ValueError, RecursionError) as err:
        reason = "nested too deeply" if isinstance(err, RecursionError) else shorten(str(err))
        raise PlotError(f"{path}: not a selection report: {reason}") from None
    return report


def _column(frame: Frame, name: str) -> np.ndarray:
    try:
        return np.asarray(frame[name], dtype=float)
    except KeyError:
        raise PlotError(f"a frame has no column {name!r}") from None


def mean_and_band(frames: Sequence[Frame], x: str = "step", y: str = "mean_return",
                  band: str = "ci") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x, mean, low, high)`` of column ``y`` across ``frames`` at the ``x`` values every frame has.

    ``band``: "ci" (95% confidence interval of the mean across frames, normal approximation;
    the mean itself for one frame), "std" (mean +- one standard deviation across frames) or
    "none" (low = high = mean).
    """
    if not frames:
        raise PlotError("no curves to draw")
    if band not in ("ci", "std", "none"):
        raise PlotError(f"band must be ci, std or none, got {band!r}")
    common = _column(frames[0], x)
    for frame in frames[1:]:
        common = np.intersect1d(common, _column(frame, x))
    if common.size == 0:
        raise PlotError(f"the curves share no {x} value")
    values = []
    for frame in frames:
        xs, ys = _column(frame, x), _column(frame, y)
        order = {value: i for i, value in enumerate(xs)}
        values.append([ys[order[value]] for value in common])
    values = np.asarray(values)
    mean = values.mean(axis=0)
    if band == "none" or len(frames) == 1:
        return common, mean, mean.copy(), mean.copy()
    spread = values.std(axis=0, ddof=1)
    if band == "ci":
        spread = 1.96 * spread / np.sqrt(len(frames))
    return common, mean, mean - spread, mean + spread


def plot_curves(ax: Any, frames: Sequence[Frame], x: str = "step", y: str = "mean_return", label: str | None = None,
                band: str = "ci", color: str | None = None, alpha: float = 0.2) -> Any:
    """Draw the mean of column ``y`` over ``frames`` (one per seed of one learner) against ``x``,
    with a shaded band (``mean_and_band``); returns the mean's line. Call once per learner on
    the same axes for a comparison.
    """
    xs, mean, low, high = mean_and_band(frames, x, y, band)
    (line,) = ax.plot(xs, mean, label=label, color=color)
    if band != "none" and len(frames) > 1:
        ax.fill_between(xs, low, high, color=line.get_color(), alpha=alpha, linewidth=0)
    return line


def plot_run(ax: Any, curve: Frame, selection: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One run: validation return vs updates (shaded +- the episodes' standard deviation) and,
    with a selection report, each candidate's offline score on a second y axis, the selected
    candidate ringed. Returns the artists: {"curve", "criterion" (or None), "selected" (or None)}.
    """
    steps, returns = _column(curve, "step"), _column(curve, "mean_return")
    (line,) = ax.plot(steps, returns, marker=".", label="validation return")
    if "std_return" in curve:
        std = _column(curve, "std_return")
        ax.fill_between(steps, returns - std, returns + std, color=line.get_color(), alpha=0.15, linewidth=0)
    ax.set_xlabel("updates")
    ax.set_ylabel("validation return")
    artists: dict[str, Any] = {"curve": line, "criterion": None, "selected": None}
    if selection:
        rows = sorted(selection["candidates"], key=lambda row: row["updates"])
        updates = np.array([row["updates"] for row in rows], dtype=float)
        scores = np.array([row["score"] for row in rows], dtype=float)
        twin = ax.twinx()
        name = selection.get("criterion", "offline")
        (crit,) = twin.plot(updates, scores, color="tab:orange", marker="s", linestyle="--",
                            label=f"offline criterion ({name})")
        twin.set_ylabel(f"offline criterion ({name}, higher is better)")
        artists["criterion"] = crit
        chosen = selection.get("selected_updates")
        if chosen is not None:
            score = scores[np.flatnonzero(updates == chosen)[0]] if chosen in updates else selection.get("selected_score")
            (ring,) = twin.plot([chosen], [score], marker="o", markersize=12, markerfacecolor="none",
                                markeredgecolor="tab:red", linestyle="none", label=f"selected ({int(chosen)} updates)")
            artists["selected"] = ring
        handles = [a for a in (line, crit, artists["selected"]) if a is not None]
        twin.legend(handles, [h.get_label() for h in handles], loc="best", fontsize="small")  # on top of both
    return artists


def plot_intervals(ax: Any, labels: Sequence[str], points: Sequence[float], lows: Sequence[float],
                   highs: Sequence[float], reference: float | None = None, color: str | None = None) -> Any:
    """Horizontal interval estimates (e.g. ``protocol.interval_estimates``: IQM with its 95% CI),
    one row per label, top to bottom in the order given; ``reference`` draws a dashed vertical
    line (a task's threshold). Returns the error-bar container.
    """
    points, lows, highs = (np.asarray(v, dtype=float) for v in (points, lows, highs))
    rows = np.arange(len(labels))[::-1]
    bars = ax.errorbar(points, rows, xerr=[points - lows, highs - points], fmt="o", capsize=4, color=color)
    ax.set_yticks(rows, labels)
    if reference is not None:
        ax.axvline(reference, color="grey", linestyle="--", linewidth=1)
    return bars


def plot_scatter(ax: Any, x: Sequence[float], y: Sequence[float], label: str | None = None,
                 xlabel: str = "offline criterion", ylabel: str = "test return", annotate: str | None = None) -> Any:
    """A scatter of ``y`` against ``x`` (e.g. each checkpoint's offline score vs its test return);
    ``annotate`` is appended to the label (e.g. the Spearman rank correlation). Returns the collection.
    """
    text = label if annotate is None else f"{label or ''} {annotate}".strip()
    points = ax.scatter(np.asarray(x, dtype=float), np.asarray(y, dtype=float), label=text, s=18, alpha=0.8)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return points


def plot_run_dir(run_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Draw one ``cq2l train`` run's curve (``plot_run``) to ``out`` (default RUN_DIR/curve.png)."""
    run_dir = Path(run_dir)
    curve_path = run_dir / CURVE_NAME
    if not curve_path.exists():
        raise PlotError(f"{run_dir}: no {CURVE_NAME} (not a cq2l train run folder?)")
    curve, selection = read_curve(curve_path), read_selection(run_dir)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
    try:
        plot_run(ax, curve, selection)
        ax.set_title(run_dir.resolve().name)
        out = Path(out) if out is not None else run_dir / FIGURE_NAME
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=120)
    finally:
        plt.close(fig)
    return out


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``cq2l plot`` to the subcommands ``sub`` (an argparse subparsers object)."""
    parser = sub.add_parser("plot", help="draw one train run's learning curve (needs matplotlib)",
                            description="Validation return vs updates from RUN_DIR/curve.csv and, if the run has "
                            "selection.json, each candidate's offline criterion, to RUN_DIR/curve.png.")
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a cq2l train --out folder")
    parser.add_argument("--out", help="image to write (default RUN_DIR/curve.png; the suffix picks the format)")
    parser.set_defaults(func=cmd_plot)
    return parser


def cmd_plot(args: argparse.Namespace) -> int:
    """`cq2l plot RUN_DIR`: write the run's curve figure; a ``Cq2lError`` (exit 2) for a bad
    folder or a missing matplotlib.
    """
    from cq2l_ros.errors import Cq2lError

    try:
        path = plot_run_dir(args.run_dir, args.out)
    except PlotError as err:
        raise Cq2lError(str(err)) from None
    print(f"wrote {path}")
    return 0
