"""Two ``cq2l train`` runs side by side: does each go as fast as one run alone?

    python benchmarks/concurrent_runs.py [--env Acrobot-v1] [--updates 3000] [--repeats 3] [--json FILE]

For each thread setting ("limited": the entry point's default, one BLAS thread per process;
"unlimited": ``CQ2L_THREADS`` = every core, which is what numpy does when nobody sets threads)
it times one run alone, then two identical runs started together, ``--repeats`` times,
interleaved, and reports the median wall times and the speed of each concurrent run relative
to one alone (1.0 = no slowdown; on N cores, N runs should each keep >= 0.8).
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

from cq2l_ros.threads import THREAD_VARIABLES

CQ2L = [sys.executable, "-m", "cq2l_ros"]


def clean_env(threads: int | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES and k != "CQ2L_THREADS"}
    if threads is not None:
        env["CQ2L_THREADS"] = str(threads)
    return env


def train_cmd(bag: Path, out: Path, env_id: str, updates: int) -> list[str]:
    return CQ2L + ["train", str(bag), "--env", env_id, "--steps", str(updates), "--eval-every", str(updates),
                   "--eval-episodes", "1", "--checkpoint-every", str(updates), "--out", str(out), "--overwrite", "--quiet"]


def timed(cmds: list[list[str]], env: dict[str, str]) -> float:
    """Start every command at once; the wall time until the last one ends."""
    start = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL) for c in cmds]
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a training run failed (exit codes {codes})")
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Acrobot-v1")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="also write the report here")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    settings = {"limited": None, "unlimited": cores}
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bag"
        subprocess.run(CQ2L + ["collect", "--env", args.env, "--policy", "random", "--steps", "5000",
                               "--rows-per-message", "100", "--out", str(bag), "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)
        times: dict[str, dict[str, list[float]]] = {s: {"alone": [], "pair": []} for s in settings}
        for rep in range(args.repeats):
            for name, threads in settings.items():
                env = clean_env(threads)
                one = [train_cmd(bag, Path(tmp) / f"{name}{rep}a", args.env, args.updates)]
                two = one + [train_cmd(bag, Path(tmp) / f"{name}{rep}b", args.env, args.updates)]
                times[name]["alone"].append(timed(one, env))
                times[name]["pair"].append(timed(two, env))
                print(f"repeat {rep}: {name}: alone {times[name]['alone'][-1]:.1f} s, "
                      f"two side by side {times[name]['pair'][-1]:.1f} s", file=sys.stderr)
    report = {"env": args.env, "updates": args.updates, "repeats": args.repeats, "cores": cores}
    for name in settings:
        alone, pair = statistics.median(times[name]["alone"]), statistics.median(times[name]["pair"])
        report[name] = {"alone_s": round(alone, 2), "pair_s": round(pair, 2),
                        "speed_each_vs_alone": round(alone / pair, 3), "raw": times[name]}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
