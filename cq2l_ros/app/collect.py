"""Make a dataset bag with a behaviour policy (``cq2l collect``).

``collect(CollectRequest) -> CollectResult``: the study and the QPU study call it for the
datasets they make, the ``cq2l`` command for the user's. Bad input is a ``Cq2lError``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cq2l_ros.app.progress import Progress
from cq2l_ros.envs import DEFAULT_ENV
from cq2l_ros.errors import Cq2lError


@dataclass(frozen=True)
class CollectRequest:
    """One dataset: ``steps`` environment steps of ``env`` by ``policy`` (``dqn`` trained online
    with a constant ``epsilon``, ``random``, ``energy``, or ``checkpoint``: the expert at
    ``checkpoint``, epsilon-greedy), seeded by ``seed``, written as a bag to ``out`` (default
    derived from the env, policy and steps). ``save_agent``: where the DQN agent's best
    snapshot goes.
    """

    env: str = DEFAULT_ENV
    steps: int = 100_000
    policy: str = "dqn"
    checkpoint: str | None = None
    epsilon: float = 0.3
    seed: int = 0
    save_agent: str | None = None
    storage: str = "mcap"
    rows_per_message: int = 1
    out: str | None = None
    quiet: bool = False

    def out_path(self) -> Path:
        """The bag to write."""
        return Path(self.out or f"{self.env.split('-')[0].lower()}_{self.policy}_{self.steps}")


@dataclass(frozen=True)
class CollectResult:
    """The bag's metadata (with ``path`` and ``storage``) and the one-line report."""

    metadata: dict[str, Any]
    text: str


def collect(request: CollectRequest) -> CollectResult:
    """Make the dataset bag, each transition stamped with its wall-clock time."""
    from cq2l_ros.behavior import collect as run_behaviour
    from cq2l_ros.data.bags import write_bag
    from cq2l_ros.protocol import check_collection_seed

    out = request.out_path()
    if out.exists():
        raise Cq2lError(f"{out} exists already; choose another --out")
    if request.steps < 1:
        raise Cq2lError("--steps must be >= 1")
    try:
        check_collection_seed(request.seed)
    except ValueError as err:
        raise Cq2lError(f"--seed: {err}") from None
    policy = request.policy
    if policy == "checkpoint":
        if not request.checkpoint:
            raise Cq2lError("--policy checkpoint needs --checkpoint PATH")
        policy = f"checkpoint:{request.checkpoint}"
    bar = Progress(f"collect {request.env}", request.steps, not request.quiet)
    try:
        made = run_behaviour(request.env, request.steps, policy, request.seed, request.epsilon,
                             lambda s, n: bar.update(s))
    except ValueError as err:  # includes CheckpointError
        raise Cq2lError(str(err)) from None
    meta = made.metadata
    write_bag(out, made.transitions, request.storage, meta, request.rows_per_message, made.times_ns)
    if request.save_agent and made.expert is not None:
        made.expert.save(request.save_agent)
        meta["agent"] = str(request.save_agent)
    meta["path"] = str(out)
    meta["storage"] = request.storage
    return CollectResult(meta, f"wrote {out}: {len(made.transitions)} transitions, {meta['episodes']} episodes, "
                               f"mean return {meta['mean_return']:.1f}, max {meta['max_return']:.0f}")
