"""FedAdam, FedYogi and FedAdagrad: a server optimizer on the pseudo-gradient.

Reddi et al. 2021, "Adaptive Federated Optimization", Algorithm 2, as written there: the
round's mean delta is the (negative) pseudo-gradient, m and v are float32 moments over the
scope, and there is no bias correction. The paper under reproduction uses FedAdam with
server lr 1e-3.

Each block is one fused step (``kernels.py``): the master and both moments are read and
written once, bit-identical to the numpy passes it replaced.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dvla.common.round_config import ConfigValue
from dvla.server.strategies import kernels
from dvla.server.strategy import BlockUpdates


class FedOpt:
    state_names = ("m", "v")

    def __init__(self, variant: str, *, lr: float, beta1: float, beta2: float, tau: float) -> None:
        if variant not in kernels.FEDOPT_VARIANTS:
            raise ValueError(
                f"unknown FedOpt variant {variant!r}; valid: {kernels.FEDOPT_VARIANTS}"
            )
        self.name = variant
        self.lr = np.float32(lr)
        self.beta1 = np.float32(beta1)
        self.beta2 = np.float32(beta2)
        self.tau = np.float32(tau)
        self.rounds = 0
        self._variant = kernels.FEDOPT_VARIANTS.index(variant)

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        self.rounds += 1

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        delta = updates.mean()
        b1, b2 = self.beta1, self.beta2
        kernels.fedopt_step(
            self._variant,
            master,
            state["m"],
            state["v"],
            delta,
            b1,
            1 - b1,
            b2,
            1 - b2,
            self.lr,
            self.tau,
        )

    def scalar_state(self) -> dict[str, Any]:
        return {"rounds": self.rounds}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        self.rounds = int(state.get("rounds", 0))
