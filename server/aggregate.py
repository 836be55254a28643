"""Fold a round's spooled bf16 updates into the float32 master, block by block.

Updates are read from their spool files (block by block) in site-id order, so a fixed set
of updates gives a bit-identical master whatever order they arrived in: floating-point
addition is not associative, and arrival order must not leak into the result. Memory is
the master, the strategy state and a few block buffers, whatever the number of sites.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvla.common.tensors import fast_kernels
from dvla.server.strategy import Strategy, SurveyingStrategy

BLOCK_ELEMS = 1 << 16  # 64 Ki elements: a block's passes stay in cache (measured fastest)
WINDOW_BYTES = 4 << 20  # of each spool mapped at a time (SpoolReader)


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
    """Blocks of a spooled bf16 update, read through a sliding read-only memory map.

    A block is a view of the page cache: no copy and no syscall per block (a pread per
    64 Ki-element block copied every spool once more, into a buffer, 3,000 times per
    site at 100 M). At most ``WINDOW_BYTES`` of each spool is mapped at a time, so mapped
    pages add that much per site to the server's resident memory, not the spool's size
    (a whole mapping counted 2 bytes x scope per site). The views a read returns are
    valid until the next read. The spool is the server's own file, sized and checked
    before it is mapped; a disk error under a mapped page ends the process (SIGBUS)
    where a read would have raised: the round's checkpoint before it is on disk, and a
    restarted server folds the round again from its spools.
    """

    def __init__(self, path: Path, numel: int) -> None:
        self.fd = os.open(path, os.O_RDONLY)
        self.size = os.fstat(self.fd).st_size
        if self.size != 2 * numel:
            os.close(self.fd)
            raise ValueError(
                f"spooled update {path} holds {self.size} bytes, the scope needs {2 * numel}"
            )
        self._map: mmap.mmap | None = None
        self._lo = self._hi = 0  # the mapped window, in bytes

    def read(self, start: int, stop: int) -> np.ndarray:
        lo, hi = 2 * start, 2 * stop
        if hi <= lo:
            return np.empty(0, dtype=np.uint16)
        if self._map is None or lo < self._lo or hi > self._hi:
            self._release()
            base = lo - lo % mmap.ALLOCATIONGRANULARITY
            end = min(self.size, max(hi, base + WINDOW_BYTES))
            self._map = mmap.mmap(self.fd, end - base, access=mmap.ACCESS_READ, offset=base)
            self._lo, self._hi = base, end
        return np.frombuffer(self._map, np.uint16, count=stop - start, offset=lo - self._lo)

    def _release(self) -> None:
        m, self._map = self._map, None
        if m is not None:
            # A caller still holding a view keeps the mapping until the view goes.
            with contextlib.suppress(BufferError):
                m.close()

    def close(self) -> None:
        self._release()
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
        self._acc = np.empty(buf32.size, dtype=np.float32)  # mean()'s, reused across blocks
        self._stack: np.ndarray | None = None  # flat, reused across blocks
        self.start = 0
        self.stop = 0
        self.scope_numel = 0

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
        n = self.stop - self.start
        k = fast_kernels(n)
        if k is not None:  # the same float32 operations, one pass per update
            acc = self._acc[:n]  # the kernel's first pass takes it as zeros
            for i, w in enumerate(self.weights):
                clip = self._clip[i] if self._clip is not None else np.float32(1)
                bits = self._readers[i].read(self.start, self.stop)
                k.add_scaled_bf16(acc, bits, clip, w, bool(clip != 1), i == 0)
            return acc
        acc = np.zeros(n, dtype=np.float32)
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
        block.scope_numel = numel
        strategy.begin_round(round)
        if isinstance(strategy, SurveyingStrategy):
            for start in range(0, numel, BLOCK_ELEMS):
                block.start, block.stop = start, min(start + BLOCK_ELEMS, numel)
                strategy.survey(block)
        for start in range(0, numel, BLOCK_ELEMS):
            stop = min(start + BLOCK_ELEMS, numel)
            block.start, block.stop = start, stop
            strategy.apply(master[start:stop], block, {k: v[start:stop] for k, v in state.items()})
    finally:
        for r in readers:
            r.close()
    return AggregationStats(time.perf_counter() - t0, len(ordered), numel)
