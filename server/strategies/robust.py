"""Robust aggregators: coordinate-wise median and trimmed mean (Yin et al. 2018).

They need every site's value of a coordinate at once, so they read the round's spooled
updates block by block (``BlockUpdates.stack``): memory is sites x block, not sites x
model. Weights are not used (each site counts once), as in the papers.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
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


_NETWORK_MAX_SITES = 32


@functools.lru_cache(maxsize=64)
def selection_network(n: int, keep: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """Comparators of Batcher's merge-exchange sort of ``n`` wires (Knuth, TAOCP 5.2.2,
    Algorithm M: 19 for 8 wires) that can reach the sorted positions ``keep``.

    Pruned backwards: a comparator whose two outputs feed none of the kept positions
    does not change them, so it is dropped."""
    pairs: list[tuple[int, int]] = []
    if n > 1:
        t = math.ceil(math.log2(n))
        p = 1 << (t - 1)
        while p > 0:
            q, r, d = 1 << (t - 1), 0, p
            while True:
                pairs.extend((i, i + d) for i in range(n - d) if i & p == r)
                if q == p:
                    break
                d, q, r = q - p, q >> 1, p
            p >>= 1
    live = set(keep)
    needed: list[tuple[int, int]] = []
    for i, j in reversed(pairs):
        if i in live or j in live:
            needed.append((i, j))
            live.update((i, j))
    return tuple(reversed(needed))


def sorted_rows(a: np.ndarray, keep: Sequence[int]) -> list[np.ndarray]:
    """Rows whose ``k``-th holds, for each ``k`` in ``keep``, the k-th smallest value of
    every column of ``a`` (sites x block). ``a`` is overwritten.

    For up to 32 sites a sorting network of element-wise min/max over whole rows runs
    several times faster than numpy's sort along a strided axis; the rows are swapped by
    reference, so each comparator costs two passes (no copy)."""
    n = a.shape[0]
    if n > _NETWORK_MAX_SITES:
        a[...] = np.sort(a.T, axis=1).T
        return list(a)
    rows = list(a)
    spare = np.empty(a.shape[1], dtype=a.dtype)
    for i, j in selection_network(n, tuple(sorted(set(keep)))):
        np.minimum(rows[i], rows[j], out=spare)
        np.maximum(rows[i], rows[j], out=rows[j])
        rows[i], spare = spare, rows[i]
    return rows


class Median(_Robust):
    name = "median"

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        n = stacked.shape[0]
        if n % 2:
            return sorted_rows(stacked, (n // 2,))[n // 2]
        s = sorted_rows(stacked, (n // 2 - 1, n // 2))
        out = s[n // 2 - 1] + s[n // 2]
        out *= np.float32(0.5)
        return out


class TrimmedMean(_Robust):
    name = "trimmed_mean"

    def __init__(self, server_lr: float, beta: float) -> None:
        super().__init__(server_lr)
        self.beta = beta

    def combine(self, stacked: np.ndarray) -> np.ndarray:
        n = stacked.shape[0]
        k = math.floor(self.beta * n)  # beta < 0.5 keeps at least one update
        rows = sorted_rows(stacked, tuple(range(k, n - k))) if k else list(stacked)
        out = rows[k].copy()
        for r in rows[k + 1 : n - k]:
            out += r
        out *= np.float32(1.0 / (n - 2 * k))
        return out
