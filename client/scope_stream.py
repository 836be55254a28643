"""The scope as one flat stream, moved chunk by chunk between the backend and the wire.

The wire and every spool see the scope as one stream (the tensors concatenated in
manifest order); the backend holds it as tensors. A chunk of the stream maps onto pieces
of consecutive tensors, and each piece is one backend block call (``read_scope``,
``write_scope``, ``read_delta``), so the daemon holds a few chunks of the scope and never
a copy of it. Before this the site held the initial scope, the global, the delta (all
float32) and two bf16 images: 18 bytes/param, a 5.4 GB site at 300 M parameters and an
OOM kill at 1 B (issue 15).

Every cast here is element-wise, so a stream built chunk by chunk is byte-identical to
the whole-array cast it replaces (tests/unit/test_scope_stream.py).
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterator

import numpy as np

from dvla.client.backend import PolicyBackend
from dvla.common.codec import StreamDigest, ordered_map
from dvla.common.delta_codecs import BlockCodec
from dvla.common.tensors import Manifest, bf16_bits_to_f32, f32_to_bf16_bits


class ScopeStream:
    """One backend's scope seen as the flat float32 (initial) or bfloat16 (global, delta)
    stream of the experiment's chunking."""

    def __init__(self, manifest: Manifest, backend: PolicyBackend, chunk_size: int) -> None:
        self.manifest = manifest
        self.backend = backend
        self.chunk_size = chunk_size
        self._offsets = manifest.offsets()
        self._starts = [start for _, start, _ in self._offsets]
        self.numel = self._offsets[-1][2] if self._offsets else 0
        # The download worker's float32 scratch (one chunk), reused: a fresh 8 MiB buffer
        # per chunk page-faults about 2,000 pages, a millisecond per 4 MiB chunk here.
        self._scratch = np.empty(0, dtype=np.float32)
        # Applied in place to each float32 chunk of the delta before it is cast or coded
        # (x, first element): the privacy stage (client/privacy.py SiteStage.apply).
        self.delta_stage: Callable[[np.ndarray, int], None] | None = None

    def pieces(self, start: int, stop: int) -> Iterator[tuple[str, int, int, int]]:
        """(tensor, first, last + 1, position in the range) of each tensor piece that
        elements ``start:stop`` of the stream cover, in order (empty tensors skipped)."""
        i = max(0, bisect.bisect_right(self._starts, start) - 1)
        pos = start
        while pos < stop:
            spec, t0, t1 = self._offsets[i]
            i += 1
            if t1 <= pos:
                continue
            end = min(stop, t1)
            yield spec.name, pos - t0, end - t0, pos - start
            pos = end

    def read_f32(self, start: int, stop: int, out: np.ndarray) -> np.ndarray:
        """Elements ``start:stop`` of the scope as the backend holds it, into ``out``."""
        for name, a, b, at in self.pieces(start, stop):
            out[at : at + b - a] = self.backend.read_scope(name, a, b)
        return out[: stop - start]

    # ------------------------------------------------------------- float32 (initial)
    def f32_chunk(self, seq: int) -> memoryview:
        """Raw bytes of chunk ``seq`` of the float32 scope (a fresh buffer: encoder
        threads call this concurrently)."""
        per = self.chunk_size // 4
        start, stop = seq * per, min(self.numel, (seq + 1) * per)
        out = np.empty(max(0, stop - start), dtype=np.float32)
        return memoryview(self.read_f32(start, stop, out)).cast("B")

    @property
    def f32_chunks(self) -> int:
        """Chunks of the float32 scope (an empty scope is one empty chunk)."""
        return max(1, -(-self.numel // (self.chunk_size // 4)))

    def f32_digest(self, threads: int = 1) -> bytes:
        """stream_digest of the float32 scope, one chunk in memory at a time."""
        d = StreamDigest()
        for raw in ordered_map(self.f32_chunk, range(self.f32_chunks), threads):
            d.update(raw)  # an empty scope is one empty chunk, as stream_digest has it
        return d.digest()

    # ------------------------------------------------------------- bfloat16 (wire)
    def write_global(self, raw_offset: int, raw: memoryview | bytes) -> None:
        """Chunk bytes of the bf16 global at ``raw_offset`` into the backend's tensors
        (called from one thread at a time: it reuses one scratch buffer)."""
        bits = np.frombuffer(raw, dtype=np.uint16)
        start = raw_offset // 2
        # A backend that widens the bits itself (into its own memory, or on its device:
        # TorchScopeBlocks) saves the float32 scratch and the copy out of it.
        widen = getattr(self.backend, "write_scope_bf16", None)
        if widen is not None:
            for name, a, b, at in self.pieces(start, start + bits.size):
                widen(name, a, bits[at : at + b - a])
            return
        if self._scratch.size < bits.size:
            self._scratch = np.empty(bits.size, dtype=np.float32)
        glob = bf16_bits_to_f32(bits, out=self._scratch[: bits.size])
        for name, a, b, at in self.pieces(start, start + bits.size):
            self.backend.write_scope(name, a, glob[at : at + b - a])

    def delta_chunk(self, seq: int) -> memoryview:
        """Raw bytes of chunk ``seq`` of the bf16 delta, cast from the backend's float32
        delta piece by piece (a fresh buffer: called from encoder threads)."""
        per = self.chunk_size // 2
        start, stop = seq * per, min(self.numel, (seq + 1) * per)
        out = np.empty(max(0, stop - start), dtype=np.uint16)
        if self.delta_stage is not None:  # float32 first: the stage works before the cast
            x = np.empty(out.size, dtype=np.float32)
            for name, a, b, at in self.pieces(start, stop):
                x[at : at + b - a] = self.backend.read_delta(name, a, b)
            self.delta_stage(x, start)
            f32_to_bf16_bits(x, out=out)
            return memoryview(out).cast("B")
        # A backend that casts its own delta (a torch one: TorchScopeBlocks) saves the
        # float32 block and numpy's cast.
        cast = getattr(self.backend, "read_delta_bf16", None)
        for name, a, b, at in self.pieces(start, stop):
            if cast is not None:
                cast(name, a, b, out[at : at + b - a])
            else:
                f32_to_bf16_bits(self.backend.read_delta(name, a, b), out=out[at : at + b - a])
        return memoryview(out).cast("B")

    # ------------------------------------------------------------- lossy codecs
    def write_global_records(
        self, codec: BlockCodec, raw_offset: int, raw: memoryview | bytes
    ) -> None:
        """Chunk bytes of the global in ``codec``'s records (``transfer.broadcast_codec``)
        at ``raw_offset``, decoded to float32 into the backend's tensors; the padding of
        the last block is dropped (one thread at a time: it reuses the scratch buffer)."""
        records = np.frombuffer(raw, dtype=np.uint8)
        n = records.size // codec.record_bytes * codec.block
        start = raw_offset // codec.record_bytes * codec.block
        stop = min(self.numel, start + n)
        if self._scratch.size < n:
            self._scratch = np.empty(n, dtype=np.float32)
        glob = codec.decode(records, self._scratch[:n])
        for name, a, b, at in self.pieces(start, stop):
            self.backend.write_scope(name, a, glob[at : at + b - a])

    def coded_delta_chunk(
        self,
        seq: int,
        codec: BlockCodec,
        chunk_size: int,
        residual_in: np.ndarray | None,
        residual_out: np.ndarray | None,
    ) -> memoryview:
        """Raw bytes of chunk ``seq`` of the delta in ``codec``'s records (``chunk_size``:
        the codec stream's, whole records). With error feedback (``residual_out`` given)
        it codes delta + ``residual_in`` (None: zero) and leaves what the code lost in
        ``residual_out``. A fresh buffer: called from encoder threads, on disjoint
        elements."""
        n_rec, start, stop = codec.chunk_span(seq, chunk_size, self.numel)
        x = np.zeros(n_rec * codec.block, dtype=np.float32)
        for name, a, b, at in self.pieces(start, stop):
            x[at : at + b - a] = self.backend.read_delta(name, a, b)
        n = stop - start
        if self.delta_stage is not None:
            self.delta_stage(x[:n], start)
        if residual_out is not None and residual_in is not None:
            x[:n] += residual_in[start:stop]
        out = np.empty(n_rec * codec.record_bytes, dtype=np.uint8)
        codec.encode(x, out)
        if residual_out is not None:
            dec = codec.decode(out, np.empty_like(x))
            np.subtract(x[:n], dec[:n], out=residual_out[start:stop])
        return memoryview(out).cast("B")
