"""Fold a round's spooled bf16 updates into the float32 master, block by block.

An update of a lossy codec (int8, int4, nf4, topk: common/delta_codecs.py) is spooled as
its records and decoded one fold block at a time into a shared float32 buffer, so a
quantized round costs no float32 copy of any site's update either; strategies see the
decoded float32 blocks.

Updates are read from their spool files (block by block) in site-id order, so a fixed set
of updates gives a bit-identical master whatever order they arrived in: floating-point
addition is not associative, and arrival order must not leak into the result. Each
block of the result is checked as it is folded: a fold that makes the master non-finite
(or Inf as the bf16 it is broadcast in) raises NonFiniteFold (``server/fold_guard.py``). Memory is
the master, the strategy state and a few block buffers, whatever the number of sites.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvla.common.delta_codecs import BlockCodec
from dvla.common.tensors import fast_kernels
from dvla.server.strategy import Strategy, SurveyingStrategy

BLOCK_ELEMS = 1 << 16  # 64 Ki elements: a block's passes stay in cache (measured fastest)
WINDOW_BYTES = 4 << 20  # of each spool mapped at a time (SpoolReader)


@dataclass(frozen=True)
class SpooledUpdate:
    site_id: str
    path: Path  # raw bf16 stream of the delta, manifest order (or its codec's records)
    weight: float  # sample count (frames or episodes)
    codec: BlockCodec | None = None  # the delta's lossy codec (None: bf16)
    # Its L2 norm, where the server summed it as the upload landed (StreamingNorm; the
    # same bits update_norms computes): None for update_norms to read the spool for it.
    norm: float | None = None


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

    def __init__(self, path: Path, numel: int, codec: BlockCodec | None = None) -> None:
        self.codec = codec
        want = 2 * numel if codec is None else codec.stream_bytes(numel)
        self.fd = os.open(path, os.O_RDONLY)
        self.size = os.fstat(self.fd).st_size
        if self.size != want:
            os.close(self.fd)
            raise ValueError(
                f"spooled update {path} holds {self.size} bytes, the scope needs {want}"
            )
        self._map: mmap.mmap | None = None
        self._lo = self._hi = 0  # the mapped window, in bytes
        # A lossy update's last block, decoded whole (it may pass the scope's end).
        self._scratch = np.empty(0 if codec is None else codec.block, np.float32)

    def _bytes(self, lo: int, hi: int, dtype: type) -> np.ndarray:
        if hi <= lo:
            return np.empty(0, dtype=dtype)
        if self._map is None or lo < self._lo or hi > self._hi:
            self._release()
            base = lo - lo % mmap.ALLOCATIONGRANULARITY
            end = min(self.size, max(hi, base + WINDOW_BYTES))
            self._map = mmap.mmap(self.fd, end - base, access=mmap.ACCESS_READ, offset=base)
            self._lo, self._hi = base, end
        count = (hi - lo) // np.dtype(dtype).itemsize
        return np.frombuffer(self._map, dtype, count=count, offset=lo - self._lo)

    def read(self, start: int, stop: int) -> np.ndarray:
        """Elements ``start:stop`` of a bf16 update, as their bits."""
        return self._bytes(2 * start, 2 * stop, np.uint16)

    def read_f32(self, start: int, stop: int, out: np.ndarray) -> np.ndarray:
        """Elements ``start:stop`` as float32, into ``out`` (``start``: a fold block's)."""
        c = self.codec
        if c is None:
            u = out.view(np.uint32)
            u[...] = self.read(start, stop)
            u <<= 16
            return out
        first, last = start // c.block, -(-stop // c.block)
        records = self._bytes(first * c.record_bytes, last * c.record_bytes, np.uint8)
        return c.decode_into(records, out, self._scratch)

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
        roots: np.ndarray | None = None,
    ) -> None:
        self._readers = readers
        self.weights = weights
        self._clip = clip  # per-update scale factors (norm clipping), or None
        # Where a factor is below float32's normal range: its root, applied twice.
        self._roots = roots if roots is not None and roots.any() else None
        self._buf = buf32
        self._acc = np.empty(buf32.size, dtype=np.float32)  # mean()'s, reused across blocks
        self._stack: np.ndarray | None = None  # flat, reused across blocks
        self._lossless = all(r.codec is None for r in readers)  # the bf16 kernel takes them
        self.start = 0
        self.stop = 0
        self.scope_numel = 0

    def _f32(self, i: int, into: np.ndarray | None = None) -> np.ndarray:
        """Update ``i``'s block as float32, cast into ``into`` (uint32, the block's length)
        or into the shared buffer."""
        u = self._buf[: self.stop - self.start] if into is None else into
        f = self._readers[i].read_f32(self.start, self.stop, u.view(np.float32))
        if self._roots is not None and self._roots[i] != 0:
            f *= self._roots[i]
            f *= self._roots[i]
        elif self._clip is not None and self._clip[i] != 1:
            f *= self._clip[i]
        return f

    def mean(self) -> np.ndarray:
        n = self.stop - self.start
        k = fast_kernels(n) if self._roots is None and self._lossless else None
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
    """L2 norm of each update (one streaming pass), for norm clipping and the norm bounds.

    Each block's sum of squares is a float32 dot, summed in float64, as it always was (a
    clipped run keeps its bits); a block whose float32 dot overflows (past 3.4e38: one
    element of 1.9e19, or a block of them at 7e16) is summed again in float64. Left in
    float32, an update of 1e20 per element had an infinite norm and a clip factor of 0:
    dropped, not scaled. In float64 nothing a finite bf16 update holds overflows: the
    largest square is 1.2e77, and 2^63 of them sum to 1e96, far under 1.8e308.
    """
    norms = []
    for u in updates:
        if u.norm is not None:  # summed as it landed: this pass, off the fold's path
            norms.append(u.norm)
            continue
        r = SpoolReader(u.path, numel, u.codec)
        total = 0.0
        buf = np.empty(min(BLOCK_ELEMS, numel), np.float32)
        try:
            for s in range(0, numel, BLOCK_ELEMS):
                stop = min(s + BLOCK_ELEMS, numel)
                total += _block_sq(r.read_f32(s, stop, buf[: stop - s]))
        finally:
            r.close()
        norms.append(total**0.5)
    return norms


def _block_sq(f: np.ndarray) -> float:
    """A fold block's sum of squares, as update_norms sums it (its docstring says why)."""
    with np.errstate(over="ignore"):
        sq = float(np.dot(f, f))
    if not math.isfinite(sq):
        d = f.astype(np.float64)
        sq = float(np.dot(d, d))
    return sq


class StreamingNorm:
    """update_norms' norm of one bf16 update, summed from its raw stream as it lands.

    The server already holds each chunk's bf16 bits while it verifies them; summing their
    squares there takes update_norms' pass (0.14-0.22 CPU-s per 100 M round of 2 sites on
    this machine, 2 x 200 MB read back from the spools) off the fold's critical path,
    where one core idles, into the upload, beside the gRPC receive. The blocks are
    update_norms' own (BLOCK_ELEMS from element 0, the scope's last one short), each
    cast into a buffer of the same length and dotted by the same ``_block_sq``, in the
    same order, so the norm has the same bits; a block that straddles two chunks waits
    in ``_carry`` for the rest. A stream fed out of order (a resumed upload, whose
    prefix was spooled by an earlier process) gives no norm: ``norm()`` is None and the
    fold reads the spool as before."""

    def __init__(self, numel: int) -> None:
        self.numel = numel
        self._next = 0  # the element the next chunk must start at
        self._total = 0.0
        self._buf = np.empty(min(BLOCK_ELEMS, max(numel, 1)), np.float32)
        self._carry = np.empty(self._buf.size, np.uint16)
        self._held = 0  # elements waiting in _carry
        self._valid = True
        self._done: float | None = None

    def feed(self, start: int, bits: np.ndarray) -> None:
        """The update's elements ``start:start + bits.size``, as bf16 bits (uint16)."""
        if not self._valid or start != self._next or self._done is not None:
            self._valid = False
            return
        self._next += bits.size
        pos = 0
        if self._held:
            take = min(self._carry.size - self._held, bits.size)
            self._carry[self._held : self._held + take] = bits[:take]
            self._held += take
            pos = take
            if self._held < self._carry.size:
                return
            self._add(self._carry)
            self._held = 0
        whole = pos + (bits.size - pos) // BLOCK_ELEMS * BLOCK_ELEMS
        for a in range(pos, whole, BLOCK_ELEMS):
            self._add(bits[a : a + BLOCK_ELEMS])
        rest = bits.size - whole
        self._carry[:rest] = bits[whole:]
        self._held = rest

    def _add(self, bits: np.ndarray) -> None:
        f = self._buf[: bits.size]
        u = f.view(np.uint32)
        u[...] = bits
        u <<= 16
        self._total += _block_sq(f)

    def norm(self) -> float | None:
        """The L2 norm, once every element was fed in order (else None)."""
        if not self._valid or self._next != self.numel:
            return None
        if self._done is None:
            if self._held:
                self._add(self._carry[: self._held])
                self._held = 0
            self._done = self._total**0.5
        return self._done


def clip_factors(norms: Sequence[float], clip_norm: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-update scale factors min(1, clip_norm / norm), as float32, and the float32
    square roots of those too small for a normal float32 (0 elsewhere).

    A factor under float32's smallest normal (1.2e-38: an update of 3.4e38 per element
    clipped to 1) would lose its digits as a subnormal, or round to 0 and drop the update
    again; such an update is scaled twice by the root instead. Every other factor is
    applied as before, so clipped honest runs keep their bits.
    """
    exact = [min(1.0, clip_norm / n) if n > 0 else 1.0 for n in norms]
    tiny = float(np.finfo(np.float32).tiny)
    roots = np.array([math.sqrt(c) if c < tiny else 0.0 for c in exact], dtype=np.float32)
    return np.array(exact, dtype=np.float32), roots


class NonFiniteFold(ArithmeticError):
    """Folding the round made an element of the master NaN or Inf as float32 or as the
    bf16 it is broadcast in, or one of the strategy's state NaN or Inf: what was folded
    so far is not a master to keep (the caller restores it)."""

    def __init__(self, round: int, start: int) -> None:
        super().__init__(
            f"folding round {round} made the master or the strategy state non-finite "
            f"from element {start}"
        )
        self.round = round
        self.start = start


# The master is broadcast as bf16: a float32 element from here up rounds to bf16 Inf
# (0x7F7F8000, halfway past the largest finite bf16, ties to the even Inf).
BROADCAST_LIMIT = float(np.uint32(0x7F7F8000).view(np.float32))


def _finite(master: np.ndarray, state: dict[str, np.ndarray]) -> bool:
    """The master's block is finite as the sites will get it (bf16), the state's as it
    is. A finite float32 dot of a block with itself bounds every element (|x| < 1.9e19)
    and runs at BLAS speed; only a block where it is not is looked at element-wise (a
    NaN fails both comparisons: max and min propagate it)."""
    with np.errstate(over="ignore", invalid="ignore"):
        bounded = not master.size or math.isfinite(float(np.dot(master, master)))
        if not bounded and not (master.max() < BROADCAST_LIMIT and master.min() > -BROADCAST_LIMIT):
            return False
        return all(
            math.isfinite(float(np.dot(a, a))) or bool(np.isfinite(a).all()) for a in state.values()
        )


def aggregate(
    master: np.ndarray,
    updates: Sequence[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    clip_norm: float | None = None,
    norms: dict[str, float] | None = None,
) -> AggregationStats:
    """Fold ``updates`` into ``master`` and ``state`` in place (``norms``: each site's
    update norm, when the caller has them already).

    Raises NonFiniteFold, part-way, where the fold makes an element non-finite: the
    master and the state then hold a part-folded round and must be restored."""
    return _fold(master, updates, strategy, state, round, clip_norm, norms, dry=False)


def fold_is_finite(
    master: np.ndarray,
    updates: Sequence[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    clip_norm: float | None = None,
    norms: dict[str, float] | None = None,
) -> bool:
    """Whether folding ``updates`` would leave the master and the state finite; nothing
    is changed (each block is folded into a copy, the strategy's scalars are put back)."""
    scalars = strategy.scalar_state()
    try:
        _fold(master, updates, strategy, state, round, clip_norm, norms, dry=True)
    except NonFiniteFold:
        return False
    finally:
        strategy.load_scalar_state(scalars)
    return True


def _fold(
    master: np.ndarray,
    updates: Sequence[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    clip_norm: float | None,
    norms: dict[str, float] | None,
    dry: bool,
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
    clip = roots = None
    if clip_norm is not None:
        known = norms or {}
        if all(u.site_id in known for u in ordered):
            got = [known[u.site_id] for u in ordered]
        else:
            got = update_norms(ordered, numel)
        clip, roots = clip_factors(got, clip_norm)
    n_block = min(BLOCK_ELEMS, numel)
    scratch = np.empty(n_block if dry else 0, np.float32)
    scratch_state = {k: np.empty(n_block if dry else 0, np.float32) for k in state}
    readers = [SpoolReader(u.path, numel, u.codec) for u in ordered]
    # An overflow is found below, block by block, and refused: not a warning to print.
    with contextlib.ExitStack() as done, np.errstate(over="ignore", invalid="ignore"):
        for r in readers:
            done.callback(r.close)
        block = _Block(readers, weights, clip, np.empty(n_block, np.uint32), roots)
        block.scope_numel = numel
        strategy.begin_round(round)
        if isinstance(strategy, SurveyingStrategy):
            for start in range(0, numel, BLOCK_ELEMS):
                block.start, block.stop = start, min(start + BLOCK_ELEMS, numel)
                strategy.survey(block)
        for start in range(0, numel, BLOCK_ELEMS):
            stop = min(start + BLOCK_ELEMS, numel)
            block.start, block.stop = start, stop
            m, st = master[start:stop], {k: v[start:stop] for k, v in state.items()}
            if dry:  # the same arithmetic on copies of the block
                m = _copy_into(scratch, m)
                st = {k: _copy_into(scratch_state[k], v) for k, v in st.items()}
            strategy.apply(m, block, st)
            if not _finite(m, st):
                raise NonFiniteFold(round, start)
    return AggregationStats(time.perf_counter() - t0, len(ordered), numel)


def _copy_into(buf: np.ndarray, a: np.ndarray) -> np.ndarray:
    out = buf[: a.size]
    out[...] = a
    return out
