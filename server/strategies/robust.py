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

from dvla.common.round_config import ConfigValue
from dvla.server.strategies import kernels
from dvla.server.strategy import BlockUpdates


class _Robust:
    state_names: tuple[str, ...] = ()

    def __init__(self, server_lr: float) -> None:
        self.server_lr = np.float32(server_lr)

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        return None

    def select(self, stacked: np.ndarray) -> tuple[int, int, np.float32]:
        """Partly sort ``stacked`` (sites x block) in place; the step is the sum of its
        rows ``lo..hi`` times ``scale``."""
        raise NotImplementedError

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        stacked = updates.stack()
        lo, hi, scale = self.select(stacked)
        kernels.fold_rows(master, stacked, lo, hi, scale, self.server_lr)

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


@functools.lru_cache(maxsize=64)
def _network_array(n: int, keep: tuple[int, ...]) -> np.ndarray:
    return np.array(selection_network(n, keep), dtype=np.int64).reshape(-1, 2)


def sorted_rows(a: np.ndarray, keep: Sequence[int]) -> list[np.ndarray]:
    """Rows whose ``k``-th holds, for each ``k`` in ``keep``, the k-th smallest value of
    every column of ``a`` (sites x block). ``a`` is overwritten.

    For up to 32 sites a sorting network runs several times faster than numpy's sort
    along a strided axis: ``kernels.compare_exchange`` applies it to tiles of columns
    that stay in cache (the numpy form, a min and a max ufunc per comparator, was half
    as fast)."""
    n = a.shape[0]
    if n > _NETWORK_MAX_SITES:
        a[...] = np.sort(a.T, axis=1).T
        return list(a)
    pairs = _network_array(n, tuple(sorted(set(keep))))
    if a.flags.c_contiguous:
        kernels.compare_exchange(a, pairs)
    else:
        work = np.ascontiguousarray(a)
        kernels.compare_exchange(work, pairs)
        a[...] = work
    return list(a)


class Median(_Robust):
    name = "median"

    def select(self, stacked: np.ndarray) -> tuple[int, int, np.float32]:
        n = stacked.shape[0]
        if n % 2:
            sorted_rows(stacked, (n // 2,))
            return n // 2, n // 2, np.float32(1.0)
        sorted_rows(stacked, (n // 2 - 1, n // 2))
        return n // 2 - 1, n // 2, np.float32(0.5)


class TrimmedMean(_Robust):
    name = "trimmed_mean"

    def __init__(self, server_lr: float, beta: float) -> None:
        super().__init__(server_lr)
        self.beta = beta

    def select(self, stacked: np.ndarray) -> tuple[int, int, np.float32]:
        n = stacked.shape[0]
        k = math.floor(self.beta * n)  # beta < 0.5 keeps at least one update
        if k:
            sorted_rows(stacked, _trim_positions(n, k))
        return k, n - k - 1, np.float32(1.0 / (n - 2 * k))


@functools.lru_cache(maxsize=64)
def _trim_positions(n: int, k: int) -> tuple[int, ...]:
    """Sorted positions that leave the n - 2k middle values on rows k..n-k-1.

    A comparator network only permutes values between wires, so once the k smallest and
    the k largest sit on their rows, the middle rows hold exactly the middle values (in
    some order). Selecting the 2k extremes is much cheaper than sorting the middle when k
    is small (16 sites, k = 1: 22 comparators instead of 63); the cheaper one is used."""
    middle = tuple(range(k, n - k))
    extremes = tuple(range(k)) + tuple(range(n - k, n))
    return min(middle, extremes, key=lambda keep: len(selection_network(n, keep)))
