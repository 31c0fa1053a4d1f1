"""Adam with per-group learning rates over a Q-function's named parameters."""

from __future__ import annotations

from typing import Any

import numpy as np

from cq2l_ros.qfunctions import QFunction


class Adam:
    """Adam (Kingma & Ba) updating ``qfunction.params`` in place.

    ``learning_rates`` maps a learning-rate group (``QFunction.lr_group``) to its rate.
    """

    def __init__(
        self,
        qfunction: QFunction,
        learning_rates: dict[str, float],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.qfunction = qfunction
        self.betas, self.eps = betas, eps
        self.rates = {}
        for name in qfunction.params:
            group = qfunction.lr_group(name)
            if group not in learning_rates:
                raise ValueError(f"no learning rate for group {group!r} (parameter {name!r})")
            self.rates[name] = float(learning_rates[group])
        self.m = {k: np.zeros_like(v) for k, v in qfunction.params.items()}
        self.v = {k: np.zeros_like(v) for k, v in qfunction.params.items()}
        self.t = 0

    def step(self, grads: dict[str, np.ndarray], lr_scale: float = 1.0) -> None:
        """One descent step on ``grads`` (gradients of the loss to minimise), every learning
        rate multiplied by ``lr_scale`` (for schedules).
        """
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1.0 - b1**self.t, 1.0 - b2**self.t
        for name, param in self.qfunction.params.items():
            g = grads[name]
            m, v = self.m[name], self.v[name]
            m *= b1
            m += (1.0 - b1) * g
            v *= b2
            v += (1.0 - b2) * g * g
            param -= lr_scale * self.rates[name] * (m / c1) / (np.sqrt(v / c2) + self.eps)

    def state(self) -> dict[str, Any]:
        """Moments and step count, for checkpoints."""
        return {"t": self.t, "m": {k: v.copy() for k, v in self.m.items()}, "v": {k: v.copy() for k, v in self.v.items()}}

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore ``state()``; shapes must match the parameters."""
        for key in ("m", "v"):
            for name, value in state[key].items():
                if name not in self.m or np.shape(value) != self.m[name].shape:
                    raise ValueError(f"optimiser state {key}.{name} does not fit the model")
        self.t = int(state["t"])
        self.m = {k: np.array(state["m"][k], dtype=float) for k in self.m}
        self.v = {k: np.array(state["v"][k], dtype=float) for k in self.v}
