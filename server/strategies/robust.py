"""Robust aggregators: coordinate-wise median and trimmed mean (Yin et al. 2018).

They need every site's value of a coordinate at once, so they read the round's spooled
updates block by block (``BlockUpdates.stack``): memory is sites x block, not sites x
model. Weights are not used (each site counts once), as in the papers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dvla.server.strategy import BlockUpdates


class _Robust:
    state_names: tuple[str, ...] = ()

    def __init__(self, server_lr: float) -> None:
        self.server_lr = np.float32(server_lr)

    def proximal_mu(self) -> float:
        return 0.0

    def begin_round(self, round: int) -> None:
        return None

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def apply(self, master: np.ndarray, updates: BlockUpdates,
              state: dict[str, np.ndarray]) -> None:
        step = self.combine(updates.stack()).astype(np.float32, copy=False)
        if self.server_lr != 1:
            step *= self.server_lr
        master += step

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None


class Median(_Robust):
    name = "median"

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        return np.median(stacked, axis=0)


class TrimmedMean(_Robust):
    name = "trimmed_mean"

    def __init__(self, server_lr: float, beta: float) -> None:
        super().__init__(server_lr)
        self.beta = beta

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        n = stacked.shape[0]
        k = math.floor(self.beta * n)  # beta < 0.5 keeps at least one update
        s = np.sort(stacked, axis=0)
        return s[k:n - k].mean(axis=0, dtype=np.float64)
