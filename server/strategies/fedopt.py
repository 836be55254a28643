"""FedAdam, FedYogi and FedAdagrad: a server optimizer on the pseudo-gradient.

Reddi et al. 2021, "Adaptive Federated Optimization", Algorithm 2, as written there: the
round's mean delta is the (negative) pseudo-gradient, m and v are float32 moments over the
scope, and there is no bias correction. The paper under reproduction uses FedAdam with
server lr 1e-3.

FedAdam's ``bias_correction`` switches on Flower's convention instead (flwr 1.42,
``flwr.server.strategy.FedAdam``): the step of round t, t counted from 1, is scaled by
sqrt(1 - beta2^(t+1)) / (1 - beta1^(t+1)), Adam's correction (Kingma & Ba 2014) with
exponent t + 1. Off, our step is 1.35, 1.57, 1.73, 1.85 times Flower's in rounds 1-4
(beta1 0.9, beta2 0.99), 2.13 times in round 12 and still 1.25 times in round 100: a
Flower-based study's lr is not ours unless the two conventions are told apart.
``tests/unit/test_strategies_flower.py`` holds every built-in strategy to Flower's own
implementation.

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

    def __init__(
        self,
        variant: str,
        *,
        lr: float,
        beta1: float,
        beta2: float,
        tau: float,
        bias_correction: bool = False,
    ) -> None:
        if variant not in kernels.FEDOPT_VARIANTS:
            raise ValueError(
                f"unknown FedOpt variant {variant!r}; valid: {kernels.FEDOPT_VARIANTS}"
            )
        if bias_correction and variant != "fedadam":
            raise ValueError(f"bias_correction is FedAdam's; {variant} has none")
        self.name = variant
        self.lr = np.float32(lr)
        self.beta1 = np.float32(beta1)
        self.beta2 = np.float32(beta2)
        self.tau = np.float32(tau)
        self.bias_correction = bias_correction
        self._corr = (lr, beta1, beta2)  # the correction in float64, as Flower's
        self.rounds = 0
        self._variant = kernels.FEDOPT_VARIANTS.index(variant)
        self._step_lr = self.lr

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        self.rounds += 1
        self._step_lr = self.lr
        if self.bias_correction:
            # Flower's exponent is its server_round + 1; ours counts the steps taken, this
            # one included: the round number, after a resume too (``rounds`` is saved).
            lr, b1, b2 = self._corr
            e = self.rounds + 1
            self._step_lr = np.float32(lr * (1 - b2**e) ** 0.5 / (1 - b1**e))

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
            self._step_lr,
            self.tau,
        )

    def scalar_state(self) -> dict[str, Any]:
        return {"rounds": self.rounds}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        self.rounds = int(state.get("rounds", 0))
