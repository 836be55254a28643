"""FedAvg (McMahan et al. 2017), FedProx (Li et al. 2020) and FedAvgM (server momentum,
Hsu et al. 2019)."""

from __future__ import annotations

from typing import Any

import numpy as np

from dvla.common.round_config import ConfigValue
from dvla.server.strategy import BlockUpdates


class FedAvg:
    name = "fedavg"
    state_names: tuple[str, ...] = ()

    def __init__(self, server_lr: float = 1.0) -> None:
        self.server_lr = np.float32(server_lr)

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        return None

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        mean = updates.mean()
        if self.server_lr != 1:
            mean *= self.server_lr
        master += mean

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None


class FedProx(FedAvg):
    """FedAvg on the server; the proximal term lives in each site's local loss, which
    the round configuration switches on."""

    name = "fedprox"

    def __init__(self, mu: float) -> None:
        super().__init__(server_lr=1.0)
        self.mu = mu

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {"proximal_mu": self.mu}


class FedAvgM:
    name = "fedavgm"
    state_names = ("momentum",)

    def __init__(self, server_lr: float, momentum: float) -> None:
        # Here, not at the top: a FedAvg server does not load these kernels (kernels.py).
        from dvla.server.strategies.kernels import fedavgm_step

        self.server_lr = np.float32(server_lr)
        self.momentum = np.float32(momentum)
        self._step = fedavgm_step

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        return None

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        # v = momentum * v + mean; master += server_lr * v, in one fused pass.
        self._step(master, state["momentum"], updates.mean(), self.momentum, self.server_lr)

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None
