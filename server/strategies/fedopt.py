"""FedAdam, FedYogi and FedAdagrad: a server optimizer on the pseudo-gradient.

Reddi et al. 2021, "Adaptive Federated Optimization", Algorithm 2, as written there: the
round's mean delta is the (negative) pseudo-gradient, m and v are float32 moments over the
scope, and there is no bias correction. The paper under reproduction uses FedAdam with
server lr 1e-3.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dvla.server.strategy import BlockUpdates

_VARIANTS = ("fedadam", "fedyogi", "fedadagrad")


class FedOpt:
    state_names = ("m", "v")

    def __init__(self, variant: str, *, lr: float, beta1: float, beta2: float,
                 tau: float) -> None:
        if variant not in _VARIANTS:
            raise ValueError(f"unknown FedOpt variant {variant!r}; valid: {_VARIANTS}")
        self.name = variant
        self.lr = np.float32(lr)
        self.beta1 = np.float32(beta1)
        self.beta2 = np.float32(beta2)
        self.tau = np.float32(tau)
        self.rounds = 0

    def proximal_mu(self) -> float:
        return 0.0

    def begin_round(self, round: int) -> None:
        self.rounds += 1

    def apply(self, master: np.ndarray, updates: BlockUpdates,
              state: dict[str, np.ndarray]) -> None:
        delta = updates.mean()
        m, v = state["m"], state["v"]
        m *= self.beta1
        m += (1 - self.beta1) * delta
        sq = np.square(delta, out=delta)  # delta is ours (a fresh buffer): reuse it
        if self.name == "fedadam":
            v *= self.beta2
            v += (1 - self.beta2) * sq
        elif self.name == "fedyogi":
            v -= (1 - self.beta2) * sq * np.sign(v - sq)
        else:
            v += sq
        master += self.lr * m / (np.sqrt(v) + self.tau)

    def scalar_state(self) -> dict[str, Any]:
        return {"rounds": self.rounds}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        self.rounds = int(state.get("rounds", 0))
