"""Fold a round's spooled bf16 updates into the float32 master, block by block.

Updates are read from their spool files (block by block) in site-id order, so a fixed set
of updates gives a bit-identical master whatever order they arrived in: floating-point
addition is not associative, and arrival order must not leak into the result. Memory is
the master, the strategy state and a few block buffers, whatever the number of sites.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvla.common.tensors import fast_kernels
from dvla.server.strategy import Strategy

BLOCK_ELEMS = 1 << 16  # 64 Ki elements: a block's passes stay in cache (measured fastest)


@dataclass(frozen=True)
class SpooledUpdate:
    site_id: str
    path: Path  # raw bf16 stream of the delta, manifest order
    weight: float  # sample count (frames or episodes)


@dataclass(frozen=True)
class AggregationStats:
    seconds: float
    num_updates: int
    num_params: int

    @property
    def params_per_s(self) -> float:
        return self.num_params * self.num_updates / max(self.seconds, 1e-12)


class SpoolReader:
    """Blocks of a spooled bf16 update, read with pread into one reused buffer.

    Not a memory map: mapped pages of every site's spool would count in the server's
    resident memory (measured: +2 bytes x scope per site), and reads here are sequential.
    """

    def __init__(self, path: Path, numel: int) -> None:
        self.fd = os.open(path, os.O_RDONLY)
        size = os.fstat(self.fd).st_size
        if size != 2 * numel:
            os.close(self.fd)
            raise ValueError(
                f"spooled update {path} holds {size} bytes, the scope needs {2 * numel}"
            )
        self._buf = np.empty(min(BLOCK_ELEMS, numel), dtype=np.uint16)

    def read(self, start: int, stop: int) -> np.ndarray:
        out = self._buf[: stop - start]
        view = memoryview(out).cast("B")
        got = os.preadv(self.fd, [view], 2 * start)
        if got != len(view):
            raise OSError(f"short read from a spooled update ({got} of {len(view)} bytes)")
        return out

    def close(self) -> None:
        os.close(self.fd)


class _Block:
    """BlockUpdates over [start, stop) of the spooled updates."""

    def __init__(
        self,
        readers: Sequence[SpoolReader],
        weights: np.ndarray,
        clip: np.ndarray | None,
        buf32: np.ndarray,
    ) -> None:
        self._readers = readers
        self.weights = weights
        self._clip = clip  # per-update scale factors (norm clipping), or None
        self._buf = buf32
        self._stack: np.ndarray | None = None  # flat, reused across blocks
        self.start = 0
        self.stop = 0

    def _f32(self, i: int, into: np.ndarray | None = None) -> np.ndarray:
        """Update ``i``'s block as float32, cast into ``into`` (uint32, the block's length)
        or into the shared buffer."""
        u = self._buf[: self.stop - self.start] if into is None else into
        u[...] = self._readers[i].read(self.start, self.stop)  # uint16 -> uint32
        u <<= 16
        f = u.view(np.float32)
        if self._clip is not None and self._clip[i] != 1:
            f *= self._clip[i]
        return f

    def mean(self) -> np.ndarray:
        acc = np.zeros(self.stop - self.start, dtype=np.float32)
        k = fast_kernels(acc.size)
        if k is not None:  # the same float32 operations, one pass per update
            for i, w in enumerate(self.weights):
                clip = self._clip[i] if self._clip is not None else np.float32(1)
                bits = self._readers[i].read(self.start, self.stop)
                k.add_scaled_bf16(acc, bits, clip, w, bool(clip != 1))
            return acc
        for i, w in enumerate(self.weights):
            f = self._f32(i)
            f *= w
            acc += f
        return acc

    def stack(self) -> np.ndarray:
        """Every update's block, sites x block, each cast straight into its row."""
        n = self.stop - self.start
        k = len(self._readers)
        if self._stack is None or self._stack.size < k * n:
            self._stack = np.empty(k * n, dtype=np.float32)
        out = self._stack[: k * n].reshape(k, n)  # C-contiguous, whatever the block length
        for i in range(k):
            self._f32(i, out[i].view(np.uint32))
        return out


def update_norms(updates: Sequence[SpooledUpdate], numel: int) -> list[float]:
    """L2 norm of each update (one streaming pass), for norm clipping."""
    norms = []
    for u in updates:
        r = SpoolReader(u.path, numel)
        total = 0.0
        try:
            for s in range(0, numel, BLOCK_ELEMS):
                f = (r.read(s, min(s + BLOCK_ELEMS, numel)).astype(np.uint32) << 16).view(
                    np.float32
                )
                total += float(np.dot(f, f))
        finally:
            r.close()
        norms.append(total**0.5)
    return norms


def aggregate(
    master: np.ndarray,
    updates: Sequence[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    clip_norm: float | None = None,
) -> AggregationStats:
    if not updates:
        raise ValueError("cannot aggregate a round with no updates")
    t0 = time.perf_counter()
    ordered = sorted(updates, key=lambda u: u.site_id)
    numel = master.size
    total = float(sum(u.weight for u in ordered))
    if not total > 0:
        raise ValueError(f"aggregation weights sum to {total}; every update needs weight > 0")
    weights = np.array([u.weight / total for u in ordered], dtype=np.float32)
    clip = None
    if clip_norm is not None:
        norms = update_norms(ordered, numel)
        clip = np.array(
            [min(1.0, clip_norm / n) if n > 0 else 1.0 for n in norms], dtype=np.float32
        )
    readers = [SpoolReader(u.path, numel) for u in ordered]
    try:
        block = _Block(readers, weights, clip, np.empty(min(BLOCK_ELEMS, numel), np.uint32))
        strategy.begin_round(round)
        for start in range(0, numel, BLOCK_ELEMS):
            stop = min(start + BLOCK_ELEMS, numel)
            block.start, block.stop = start, stop
            strategy.apply(master[start:stop], block, {k: v[start:stop] for k, v in state.items()})
    finally:
        for r in readers:
            r.close()
    return AggregationStats(time.perf_counter() - t0, len(ordered), numel)
