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

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        step = self.combine(updates.stack()).astype(np.float32, copy=False)
        if self.server_lr != 1:
            step *= self.server_lr
        master += step

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None


_NETWORK_MAX_SITES = 16


def sort_columns(a: np.ndarray) -> np.ndarray:
    """Sort each column of ``a`` (sites x block) in place, ascending.

    For few sites an odd-even transposition network of element-wise min/max over whole
    rows is several times faster than numpy's per-column sort along a strided axis.
    """
    n = a.shape[0]
    if n > _NETWORK_MAX_SITES:
        a[...] = np.sort(a.T, axis=1).T
        return a
    tmp = np.empty(a.shape[1], dtype=a.dtype)
    for phase in range(n):
        for i in range(phase % 2, n - 1, 2):
            np.minimum(a[i], a[i + 1], out=tmp)
            np.maximum(a[i], a[i + 1], out=a[i + 1])
            a[i] = tmp
    return a


class Median(_Robust):
    name = "median"

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        n = stacked.shape[0]
        s = sort_columns(stacked)
        if n % 2:
            return s[n // 2]
        return (s[n // 2 - 1] + s[n // 2]) * np.float32(0.5)


class TrimmedMean(_Robust):
    name = "trimmed_mean"

    def __init__(self, server_lr: float, beta: float) -> None:
        super().__init__(server_lr)
        self.beta = beta

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        n = stacked.shape[0]
        k = math.floor(self.beta * n)  # beta < 0.5 keeps at least one update
        s = sort_columns(stacked)
        return s[k : n - k].mean(axis=0, dtype=np.float32)
