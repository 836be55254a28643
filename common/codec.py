"""Chunked, compressed, checksummed byte streams: the bulk transfer codec.

A stream is split into chunks of ``chunk_size`` raw bytes (the last may be shorter). Each
chunk is sent as its own frame, so a receiver validates and commits it on its own: sequence
number, raw offset and length, XXH3-64 checksum of the raw bytes, and a zstd frame whose declared
content size must equal the raw length (a frame that decompresses past it, a "zstd bomb",
is refused before any memory is allocated for it). The stream ends with the digest of the
whole: a hash list, the SHA-256 of the XXH3-128 digests of its chunks in order
(``StreamDigest``). XXH3 runs at 25 GB/s here where SHA-256 over every byte ran at
1.6 GB/s, and every process on a round's path hashed each stream once: that was a fifth of
a round's CPU. XXH3 is not cryptographic: the digest guards against corruption and
mix-ups (a resumed upload, a site's initial weights); TLS guards against tampering.
Nothing here knows about gRPC or protobuf.
"""

from __future__ import annotations

import hashlib
import os
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import xxhash
import zstandard

from dvla.common.tensors import fast_kernels

Compression = Literal["none", "zstd", "zstd_byte_shuffle"]
COMPRESSIONS: tuple[Compression, ...] = ("none", "zstd", "zstd_byte_shuffle")
# zstd's worst-case expansion for incompressible input is tiny; this bound also refuses a
# frame that is absurdly larger than the raw bytes it claims to hold.
_FRAME_SLACK_BYTES = 64 * 1024


class StreamError(ValueError):
    """A chunk or a stream that breaks the transfer contract. ``reason`` is a stable label."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class StreamFormat:
    compression: Compression
    chunk_size: int
    itemsize: int  # element size of the wire dtype; byte shuffle splits into this many planes
    total_raw_bytes: int

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression {self.compression!r}; valid: {COMPRESSIONS}")
        if self.chunk_size <= 0 or self.chunk_size % 4:
            raise ValueError(f"chunk size must be a positive multiple of 4, got {self.chunk_size}")
        if self.total_raw_bytes % self.itemsize:
            raise ValueError(
                f"stream of {self.total_raw_bytes} bytes is not a whole number "
                f"of {self.itemsize}-byte elements"
            )

    @property
    def num_chunks(self) -> int:
        return max(1, -(-self.total_raw_bytes // self.chunk_size))

    def chunk_span(self, seq: int) -> tuple[int, int]:
        """(raw offset, raw length) of chunk ``seq``."""
        off = seq * self.chunk_size
        return off, max(0, min(self.chunk_size, self.total_raw_bytes - off))


class StreamDigest:
    """The digest of a whole stream: SHA-256 over the XXH3-128 of each chunk, in order.

    ``update`` takes one whole chunk at a time, so the digest depends on the chunking:
    every party of an experiment uses its ``transfer.chunk_size_bytes``."""

    __slots__ = ("_sha",)

    def __init__(self) -> None:
        self._sha = hashlib.sha256()

    def update(self, chunk: bytes | memoryview) -> None:
        self._sha.update(xxhash.xxh3_128_digest(chunk))

    def digest(self) -> bytes:
        return self._sha.digest()

    def hexdigest(self) -> str:
        return self._sha.hexdigest()


def digest_chunks(data: bytes | memoryview | np.ndarray, chunk_size: int) -> StreamDigest:
    """A StreamDigest of ``data`` cut into ``chunk_size`` chunks, left open: no chunk for
    empty data (the prefix of a stream received so far)."""
    view = memoryview(np.ascontiguousarray(data) if isinstance(data, np.ndarray) else data)
    view = view.cast("B")
    d = StreamDigest()
    for off in range(0, len(view), chunk_size):
        d.update(view[off : off + chunk_size])
    return d


def stream_digest(data: bytes | memoryview | np.ndarray, chunk_size: int) -> bytes:
    """StreamDigest of a whole stream (an empty stream is one empty chunk)."""
    view = memoryview(np.ascontiguousarray(data) if isinstance(data, np.ndarray) else data)
    d = digest_chunks(view, chunk_size)
    if not view.nbytes:
        d.update(b"")
    return d.digest()


def file_digest(path: str | os.PathLike[str], chunk_size: int) -> bytes:
    """StreamDigest of a file's bytes (a spool), read chunk by chunk."""
    d = StreamDigest()
    buf = memoryview(bytearray(chunk_size))
    with open(path, "rb", buffering=0) as f:
        n = f.readinto(buf)
        d.update(buf[:n])  # an empty stream is one empty chunk
        while n == chunk_size and (n := f.readinto(buf)):
            d.update(buf[:n])
    return d.digest()


def spooled_prefix(
    path: str | os.PathLike[str],
    fmt: StreamFormat,
    checksums: Iterable[int],
    dest: memoryview | None = None,
) -> Iterator[memoryview]:
    """Chunks 0, 1, ... of a spool of ``fmt``'s raw stream whose bytes match ``checksums``
    (each chunk's XXH3-64, as recorded when it was written), up to the first that does
    not: what a killed process had written, minus what never reached the disk. Each chunk
    is read into ``dest`` at its raw offset when given, else into one reused buffer."""
    try:
        if os.path.getsize(path) != fmt.total_raw_bytes:
            return
    except OSError:
        return
    scratch = memoryview(bytearray(fmt.chunk_size if dest is None else 0))
    with open(path, "rb", buffering=0) as f:
        for seq, want in enumerate(checksums):
            if seq >= fmt.num_chunks:
                return
            off, length = fmt.chunk_span(seq)
            part = scratch[:length] if dest is None else dest[off : off + length]
            if f.readinto(part) != length or xxhash.xxh3_64_intdigest(part) != want:
                return
            yield part


@dataclass(frozen=True, slots=True)
class EncodedChunk:
    seq: int
    raw_offset: int
    raw_length: int
    frame: bytes
    raw_xxh3_64: int


_LITTLE = sys.byteorder == "little"


def _shuffle(raw: memoryview, itemsize: int) -> memoryview:
    """Byte planes: all first bytes, then all second bytes, ...

    Two-byte elements (bf16, the hot path) are split with a shift and two narrowing
    copies (4.4 GB/s here, 2x the strided copies the generic path uses)."""
    if not len(raw):
        return memoryview(b"")
    if itemsize == 2 and _LITTLE:
        x = np.frombuffer(raw, dtype=np.uint16)
        n = x.size
        out = np.empty(2 * n, dtype=np.uint8)
        k = fast_kernels(n)
        if k is not None:
            k.split_planes(x, out[:n], out[n:])
            return out.data.cast("B")
        np.copyto(out[:n], x, casting="unsafe")  # low bytes
        np.copyto(out[n:], x >> 8, casting="unsafe")
        return out.data.cast("B")
    a = np.frombuffer(raw, dtype=np.uint8).reshape(-1, itemsize)
    planes = np.empty((itemsize, a.shape[0]), dtype=np.uint8)
    for i in range(itemsize):
        planes[i] = a[:, i]
    return planes.data.cast("B")


def _unshuffle(data: bytes, itemsize: int, out: memoryview | None = None) -> memoryview:
    """Interleave byte planes back into elements, into ``out`` when given."""
    dest = np.empty(len(data), dtype=np.uint8) if out is None else np.frombuffer(out, np.uint8)
    if not len(data):
        return dest.data.cast("B")
    planes = np.frombuffer(data, dtype=np.uint8).reshape(itemsize, -1)
    if itemsize == 2 and _LITTLE and dest.ctypes.data % 2 == 0:
        d16 = dest.view(np.uint16)
        k = fast_kernels(d16.size)
        if k is not None:
            k.join_planes(planes[0], planes[1], d16)
            return dest.data.cast("B")
        np.left_shift(planes[1], 8, out=d16, dtype=np.uint16)
        np.bitwise_or(d16, planes[0], out=d16)
    else:
        grid = dest.reshape(-1, itemsize)
        for i in range(itemsize):
            grid[:, i] = planes[i]
    return dest.data.cast("B")


# zstd tuned for the byte planes of float tensors (``level=None``): the exponent plane is
# almost all literals, so the smallest match finder zstd allows (hash_log 6, min_match 7)
# leaves the work to its Huffman coder. Measured on bf16 deltas here: compression 2.8x and
# decompression 1.5x faster than level 1, and 2% smaller (4 MiB chunks,
# measured with the zstandard module; no bench script keeps this figure).
PLANE_PARAMS = dict(
    window_log=20,
    hash_log=6,
    chain_log=6,
    search_log=1,
    min_match=7,
    target_length=0,
    strategy=zstandard.STRATEGY_FAST,
    write_content_size=True,
)
_local = threading.local()


def compressor(level: int | None) -> zstandard.ZstdCompressor:
    """This thread's compressor for ``level`` (None: the byte-plane profile)."""
    cache = _local.__dict__.setdefault("compressors", {})
    c = cache.get(level)
    if c is None:
        if level is None:
            params = zstandard.ZstdCompressionParameters(**PLANE_PARAMS)
            c = zstandard.ZstdCompressor(compression_params=params)
        else:
            c = zstandard.ZstdCompressor(level=level, write_content_size=True)
        cache[level] = c
    return c


def _decompressor() -> zstandard.ZstdDecompressor:
    d = getattr(_local, "decompressor", None)
    if d is None:
        d = _local.decompressor = zstandard.ZstdDecompressor()
    return d


class ChunkEncoder:
    """Encodes chunks of a raw buffer; thread-safe (one zstd context per thread)."""

    def __init__(self, fmt: StreamFormat, level: int | None = None) -> None:
        self.fmt = fmt
        self.level = level

    def encode(self, seq: int, raw: memoryview) -> EncodedChunk:
        off, length = self.fmt.chunk_span(seq)
        if len(raw) != length:
            raise ValueError(f"chunk {seq} holds {len(raw)} bytes, expected {length}")
        checksum = xxhash.xxh3_64_intdigest(raw)
        comp = self.fmt.compression
        if comp == "none":
            frame = bytes(raw)
        else:
            data = _shuffle(raw, self.fmt.itemsize) if comp == "zstd_byte_shuffle" else raw
            frame = compressor(self.level).compress(data)
        return EncodedChunk(seq, off, length, frame, checksum)

    def encode_buffer(
        self, buf: memoryview, start_seq: int = 0, threads: int = 1
    ) -> Iterator[EncodedChunk]:
        """Encode ``buf`` (the whole raw stream) from ``start_seq`` on, in order."""

        def raw(seq: int) -> memoryview:
            off, length = self.fmt.chunk_span(seq)
            return buf[off : off + length]

        return self.encode_lazy(raw, start_seq, threads)

    def encode_lazy(
        self, raw: Callable[[int], memoryview | bytes], start_seq: int = 0, threads: int = 1
    ) -> Iterator[EncodedChunk]:
        """Encode chunks whose raw bytes ``raw(seq)`` produces on demand, in order.

        With threads > 1 chunks are produced and compressed ahead in a small pool (zstd
        and numpy release the GIL); at most 2 x threads chunks are in flight at once, so
        memory stays bounded whatever the stream's size.
        """

        def one(seq: int) -> EncodedChunk:
            return self.encode(seq, memoryview(raw(seq)))

        return ordered_map(one, range(start_seq, self.fmt.num_chunks), threads)


def ordered_map[T](fn: Callable[[int], T], items: range, threads: int) -> Iterator[T]:
    """``map(fn, items)`` computed ahead in a small thread pool, yielded in order.

    At most 2 x threads results are in flight at once, so memory stays bounded whatever
    the length of the stream (zstd and numpy release the GIL, so threads do help).
    """
    if threads <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="dvla-codec") as pool:
        pending: deque[Future[T]] = deque()
        for i in items:
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
            pending.append(pool.submit(fn, i))
        while pending:
            yield pending.popleft().result()


def check_chunk_header(
    fmt: StreamFormat,
    expected_seq: int,
    seq: int,
    raw_offset: int,
    raw_length: int,
    frame_length: int,
) -> int:
    """Check what a chunk claims (order, span, frame size) against the stream format,
    before any memory or CPU is spent on its frame; return its raw length. Every number
    here comes from the peer: only the format's own figures size anything."""
    if seq != expected_seq:
        kind = "duplicate" if seq < expected_seq else "gap"
        raise StreamError(
            f"chunk_{kind}", f"chunk seq {seq} out of order (expected {expected_seq}: {kind})"
        )
    if seq >= fmt.num_chunks:
        raise StreamError(
            "chunk_extra", f"chunk seq {seq} past the stream's {fmt.num_chunks} chunks"
        )
    off, length = fmt.chunk_span(seq)
    if raw_offset != off or raw_length != length:
        raise StreamError(
            "chunk_span",
            f"chunk {seq} claims offset {raw_offset} length "
            f"{raw_length}; the stream format gives offset {off} length {length}",
        )
    limit = length if fmt.compression == "none" else length + _FRAME_SLACK_BYTES
    if frame_length > limit:
        raise StreamError(
            "chunk_too_large",
            f"chunk {seq} frame is {frame_length} bytes for {length} raw bytes (limit {limit})",
        )
    return length


def decode_chunk(
    fmt: StreamFormat,
    expected_seq: int,
    seq: int,
    raw_offset: int,
    raw_length: int,
    frame: bytes | memoryview,
    raw_xxh3_64: int,
    out: memoryview | None = None,
) -> bytes | memoryview:
    """Validate one received chunk against the stream format and return its raw bytes
    (in ``out``, a buffer of the chunk's raw length, when given: a byte-shuffled chunk
    is decoded straight into it). ``out`` may hold garbage when the chunk is refused."""
    length = check_chunk_header(fmt, expected_seq, seq, raw_offset, raw_length, len(frame))
    raw: bytes | memoryview
    if fmt.compression == "none":
        raw = frame
    else:
        try:
            declared = zstandard.frame_content_size(frame)
        except zstandard.ZstdError as err:
            raise StreamError("bad_frame", f"chunk {seq}: not a zstd frame ({err})") from None
        if declared != length:
            raise StreamError(
                "decompressed_size",
                f"chunk {seq}: zstd frame declares {declared} bytes, the chunk holds {length}",
            )
        try:
            # One frame per chunk: bytes after it would be data nobody checked.
            raw = _decompressor().decompress(frame, max_output_size=length, allow_extra_data=False)
        except zstandard.ZstdError as err:
            raise StreamError(
                "bad_frame",
                f"chunk {seq}: zstd frame is corrupt or followed by other bytes ({err}); "
                "a chunk is exactly one zstd frame",
            ) from None
        if fmt.compression == "zstd_byte_shuffle":
            if len(raw) != length:
                raise StreamError(
                    "decompressed_size",
                    f"chunk {seq}: decompressed to {len(raw)} bytes, expected {length}",
                )
            raw = _unshuffle(raw, fmt.itemsize, out)
            out = None  # decoded in place
    if len(raw) != length:
        raise StreamError(
            "decompressed_size", f"chunk {seq}: {len(raw)} raw bytes, expected {length}"
        )
    if xxhash.xxh3_64_intdigest(raw) != raw_xxh3_64:
        raise StreamError(
            "bad_checksum",
            f"chunk {seq}: checksum (XXH3-64) mismatch (the bytes were corrupted in transit)",
        )
    if out is not None:
        out[:] = raw
        return out
    return raw


class StreamVerifier:
    """Tracks the expected next chunk and the running digest of a received stream."""

    def __init__(
        self, fmt: StreamFormat, start_seq: int = 0, hasher: StreamDigest | None = None
    ) -> None:
        self.fmt = fmt
        self.next_seq = start_seq
        self.hasher = hasher if hasher is not None else StreamDigest()

    def accept(
        self,
        seq: int,
        raw_offset: int,
        raw_length: int,
        frame: bytes,
        raw_xxh3_64: int,
        out: memoryview | None = None,
    ) -> bytes | memoryview:
        """Validate and commit the next chunk; return its raw bytes (see decode_chunk)."""
        raw = self.check(seq, raw_offset, raw_length, frame, raw_xxh3_64, out)
        self.commit(raw)
        return raw

    def check(
        self,
        seq: int,
        raw_offset: int,
        raw_length: int,
        frame: bytes,
        raw_xxh3_64: int,
        out: memoryview | None = None,
    ) -> bytes | memoryview:
        """Validate the next chunk without committing it (the verifier does not move)."""
        return decode_chunk(
            self.fmt, self.next_seq, seq, raw_offset, raw_length, frame, raw_xxh3_64, out
        )

    def commit(self, raw: bytes | memoryview) -> None:
        self.hasher.update(raw)
        self.next_seq += 1

    def finish(self, num_chunks: int, total_raw_bytes: int, sha256: bytes) -> None:
        if self.next_seq != self.fmt.num_chunks:
            raise StreamError(
                "stream_incomplete",
                f"stream ended after {self.next_seq} of {self.fmt.num_chunks} chunks",
            )
        if num_chunks != self.fmt.num_chunks or total_raw_bytes != self.fmt.total_raw_bytes:
            raise StreamError(
                "trailer_mismatch",
                f"trailer says {num_chunks} chunks / "
                f"{total_raw_bytes} bytes, the stream had "
                f"{self.fmt.num_chunks} / {self.fmt.total_raw_bytes}",
            )
        if self.hasher.digest() != sha256:
            raise StreamError(
                "bad_digest", "the digest of the whole stream does not match its trailer"
            )
