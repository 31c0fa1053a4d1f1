"""Vectorised sweeps: S CartPole-v0 runs as one stacked computation vs one run, on one core.

    CQ2L_THREADS=1 python benchmarks/sweep_vectorised.py [--members 1,2,5,10] [--steps 20000]
        [--repeats 3] [--json benchmarks/results/sweep_vectorised.json]

Each point is the wall time of one ``cq2l sweep BAG --seeds 0:S --vectorise --jobs 1`` (S seeds
of CQ2L on a random-policy bag; S = 1 is a plain ``cq2l train`` run, since a single member
runs alone), process start, kernel cache load, evaluations and files included. Two settings:

- ``training``: the training computation (one evaluation episode at the end, ``--select none``);
- ``default``: ``cq2l train``'s own defaults (10 validation episodes every 1000 updates, FQE
  selection over 5 candidates); a group plays its members' validation episodes together
  (``stacked.stacked_validation``) and scores all their candidates in one stacked FQE
  (``selection.select_checkpoints``).

The sizes are interleaved within each repeat (1, 2, 5, 10, 1, 2, ...) and each figure is the
median over the repeats; ``ratio_to_one_run`` is the median time of S members over that of one
run (the goal: S = 10 within 3x); ``update_*`` are the same for the updates alone (the members'
``train_seconds`` summed). Run it alone on a quiet machine: it times wall clock.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CQ2L = [sys.executable, "-m", "cq2l_ros"]
SETTINGS = {
    "training": ["--eval-every", "0", "--eval-episodes", "1", "--select", "none"],
    "default": [],
}


def update_seconds(out: Path) -> float:
    """The updates' share of a sweep: the sum of its members' ``train_seconds`` (for a stacked
    group, each member holds its share of the group's update time)."""
    return sum(json.loads(p.read_text())["train_seconds"] for p in out.glob("*/result.json"))


def sweep_seconds(bag: Path, out: Path, members: int, steps: int, extra: list[str]) -> float:
    """Wall time of one vectorised sweep of ``members`` seeds into the fresh folder ``out``."""
    cmd = CQ2L + ["sweep", str(bag), "--env", "CartPole-v0", "--seeds", f"0:{members}", "--steps", str(steps),
                  "--vectorise", "--jobs", "1", "--out", str(out), "--quiet", *extra]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "CQ2L_THREADS": "1"})
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--members", default="1,2,5,10", help="sweep sizes S (default 1,2,5,10; 1 must be first)")
    parser.add_argument("--steps", type=int, default=20_000, help="updates per run (default 20000, cq2l train's)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats (default 3)")
    parser.add_argument("--settings", default="training,default", help="which settings (default training,default)")
    parser.add_argument("--json", help="also write the report here")
    args = parser.parse_args()
    sizes = [int(s) for s in args.members.split(",")]
    chosen = args.settings.split(",")
    times: dict[str, dict[int, list[float]]] = {name: {s: [] for s in sizes} for name in chosen}
    updates: dict[str, dict[int, list[float]]] = {name: {s: [] for s in sizes} for name in chosen}
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bag"
        subprocess.run(CQ2L + ["collect", "--env", "CartPole-v0", "--policy", "random", "--steps", "3000",
                               "--rows-per-message", "100", "--out", str(bag), "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)
        # One untimed sweep fills numba's cache, so no point pays the compile.
        sweep_seconds(bag, Path(tmp) / "warm", 2, 10, SETTINGS["training"])
        for repeat in range(args.repeats):
            for name in chosen:
                for size in sizes:
                    out = Path(tmp) / f"{name}-{size}-{repeat}"
                    seconds = sweep_seconds(bag, out, size, args.steps, SETTINGS[name])
                    times[name][size].append(seconds)
                    updates[name][size].append(update_seconds(out))
                    print(f"repeat {repeat}, {name}, S={size}: {seconds:.1f} s (updates {updates[name][size][-1]:.1f} s)",
                          file=sys.stderr)
    report: dict = {"env": "CartPole-v0", "steps": args.steps, "repeats": args.repeats, "threads": 1,
                    "command": "CQ2L_THREADS=1 python benchmarks/sweep_vectorised.py " + " ".join(sys.argv[1:]),
                    "settings": {name: " ".join(SETTINGS[name]) or "cq2l train defaults" for name in chosen}}
    for name in chosen:
        one, one_updates = statistics.median(times[name][sizes[0]]), statistics.median(updates[name][sizes[0]])
        report[name] = {str(s): {"median_s": round(statistics.median(times[name][s]), 2),
                                 "runs_s": [round(t, 2) for t in times[name][s]],
                                 "ratio_to_one_run": round(statistics.median(times[name][s]) / one, 2),
                                 "update_median_s": round(statistics.median(updates[name][s]), 2),
                                 "update_ratio_to_one_run": round(statistics.median(updates[name][s]) / one_updates, 2)}
                        for s in sizes}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
