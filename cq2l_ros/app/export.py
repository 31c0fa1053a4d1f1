"""Write a checkpoint's policy circuits as OpenQASM 3 programs plus a sidecar JSON (``cq2l export``).

``export(ExportRequest) -> ExportResult``; bad input is a ``Cq2lError``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cq2l_ros.errors import Cq2lError


@dataclass(frozen=True)
class ExportRequest:
    """The programs of the checkpoint at ``checkpoint`` to ``qasm`` (one per policy network),
    with one observation ``obs`` bound or the inputs as parameters; with ``backend``,
    transpiled for that device (``optimization_level``, ``transpile_seed``) and its shots set
    so that each Q-value has standard error ``target_se``.
    """

    checkpoint: str
    qasm: str
    obs: Sequence[float] | None = None
    backend: str | None = None
    optimization_level: int = 2
    transpile_seed: int = 0
    target_se: float = 0.01


@dataclass(frozen=True)
class ExportResult:
    """The files written, the transpile reports (with ``backend``) and the report lines."""

    written: list[Path]
    reports: dict[str, Any]
    text: str


def export(request: ExportRequest) -> ExportResult:
    """Write the programs and the sidecar; never over the checkpoint read."""
    from cq2l_ros.checkpoint import Checkpoint, CheckpointError
    from cq2l_ros.export.qasm import ExportError, export_qasm

    obs = None if request.obs is None else list(request.obs)
    reports: dict[str, Any] = {}
    try:
        checkpoint = Checkpoint.load(request.checkpoint)
        if request.backend is None:
            written = export_qasm(checkpoint, request.qasm, obs, inputs=[request.checkpoint])
        else:
            from cq2l_ros.export.device import export_device

            written, reports = export_device(checkpoint, request.qasm, request.backend, obs, request.transpile_seed,
                                             request.optimization_level, request.target_se,
                                             inputs=[request.checkpoint])
    except (CheckpointError, ExportError) as err:
        raise Cq2lError(str(err)) from None
    except OSError as err:
        raise Cq2lError(f"{request.qasm}: cannot write: {err.strerror or err}") from None
    lines = ["wrote " + ", ".join(str(p) for p in written)]
    lines += [f"{name} on {r['backend']}: depth {r['logical_depth']} -> {r['depth']}, two-qubit gates "
              f"{r['logical_two_qubit_gates']} -> {r['two_qubit_gates']}, estimated fidelity "
              f"{r['estimated_fidelity']:.3f}" for name, r in reports.items()]
    return ExportResult(list(written), reports, "\n".join(lines))
