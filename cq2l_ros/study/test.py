"""Phase 3, test: every candidate played on the protocol's test episodes of its training seed."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

from cq2l_ros import protocol
from cq2l_ros.fileio import write_atomic
from cq2l_ros.study.tune import candidate_q_values, evaluate_batched

if TYPE_CHECKING:
    pass

#: Training seeds of the full study, and test episodes per seed.

# ---- phase 3: test ----------------------------------------------------------------------


def _test_task(task: tuple[str, str, int, int]) -> tuple[str, list[float]]:
    path, env_id, seed, episodes = task
    from cq2l_ros.envs import env_spec

    q_values = candidate_q_values(path, env_spec(env_id).n_actions)
    return path, evaluate_batched(q_values, env_id, protocol.TEST, seed, episodes)


def test_returns(records: Sequence[dict], env_id: str, episodes: int, done_file: Path, jobs: int = 1,
                 log: Callable[[str], None] = print) -> dict[str, float]:
    """Phase 3: the mean test return of every candidate (on its training seed's test
    episodes), cached in ``done_file`` by path, with each file's digest beside it
    (``<done_file>.digests.json``): a candidate whose file changed since it was tested (its run
    trained again) is tested again. Entries written before digests were kept are trusted.
    """
    import numpy as np

    cache: dict[str, float] = json.loads(done_file.read_text()) if done_file.exists() else {}
    digest_file = done_file.with_suffix(".digests.json")
    digests: dict[str, str] = json.loads(digest_file.read_text()) if digest_file.exists() else {}
    current = {c["path"]: _file_digest(c["path"]) for r in records for c in r["candidates"]}
    for path, digest in current.items():
        if path in cache and digests.get(path, digest) != digest:
            del cache[path]
    tasks = [(c["path"], env_id, r["seed"], episodes) for r in records for c in r["candidates"]
             if c["path"] not in cache]
    log(f"  test: {len(tasks)} candidates x {episodes} test episodes")
    results: Iterable[tuple[str, list[float]]]
    if jobs <= 1:
        results = map(_test_task, tasks)
    else:
        pool = ProcessPoolExecutor(jobs)
        results = pool.map(_test_task, tasks, chunksize=4)
    try:
        for i, (path, returns) in enumerate(results, 1):
            cache[path], digests[path] = float(np.mean(returns)), current[path]
            if i % 50 == 0 or i == len(tasks):
                # returns first: stopped between the two writes, a new return sits beside the old
                # digest (tested again next time), never an old return beside the new digest
                write_atomic(done_file, json.dumps(cache, indent=1) + "\n")
                write_atomic(digest_file, json.dumps(digests, indent=1) + "\n")
    finally:
        if jobs > 1:
            pool.shutdown(wait=True, cancel_futures=True)  # on Ctrl-C the candidates not started are dropped
    return cache


def _file_digest(path: str) -> str:
    """SHA-256 of a candidate's file (a d3rlpy model, or a checkpoint JSON)."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
