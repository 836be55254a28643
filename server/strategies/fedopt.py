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

    def __init__(self, variant: str, *, lr: float, beta1: float, beta2: float, tau: float) -> None:
        if variant not in _VARIANTS:
            raise ValueError(f"unknown FedOpt variant {variant!r}; valid: {_VARIANTS}")
        self.name = variant
        self.lr = np.float32(lr)
        self.beta1 = np.float32(beta1)
        self.beta2 = np.float32(beta2)
        self.tau = np.float32(tau)
        self.rounds = 0
        self._tmp: np.ndarray | None = None

    def proximal_mu(self) -> float:
        return 0.0

    def begin_round(self, round: int) -> None:
        self.rounds += 1

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        delta = updates.mean()  # a fresh buffer: ours to overwrite
        m, v = state["m"], state["v"]
        tmp = self._scratch(delta.size)
        # In place, one block at a time: each pass stays in cache (no model-sized
        # temporaries, and the strategy costs less than the aggregation that feeds it).
        m *= self.beta1
        np.multiply(delta, 1 - self.beta1, out=tmp)
        m += tmp
        sq = np.square(delta, out=delta)
        if self.name == "fedadam":
            v *= self.beta2
            sq *= 1 - self.beta2
            v += sq
        elif self.name == "fedyogi":
            # v -= (1 - beta2) * sq * sign(v - sq), with copysign for sign-then-multiply
            # (one pass fewer; only v == sq > 0 exactly, where sign is 0, differs).
            np.subtract(v, sq, out=tmp)
            np.copysign(sq, tmp, out=tmp)
            tmp *= 1 - self.beta2
            v -= tmp
        else:
            v += sq
        np.sqrt(v, out=tmp)
        tmp += self.tau
        np.divide(m, tmp, out=tmp)
        tmp *= self.lr
        master += tmp

    def _scratch(self, n: int) -> np.ndarray:
        if self._tmp is None or self._tmp.size < n:
            self._tmp = np.empty(n, dtype=np.float32)
        return self._tmp[:n]

    def scalar_state(self) -> dict[str, Any]:
        return {"rounds": self.rounds}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        self.rounds = int(state.get("rounds", 0))
