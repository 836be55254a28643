"""The round's broadcast: the bfloat16 image of the float32 master, encoded once.

Under a lossy ``transfer.broadcast_codec`` (int8, int4, nf4) it is instead the codec's
records of the float32 master, each chunk a whole number of records and declaring them
(codec, block size, scale count), as a site's coded delta does; there is no error
feedback: each round codes the exact master afresh.

Encoding (cast + compression) happens once per round, not once per site: the chunk
messages go to a spool file with an in-memory index, serialized as a Download stream sends
them (``common/chunkwire``), and every Download stream (and every resumed one) reads them
from there and sends those bytes as they are. Memory stays bounded: the cast is done
chunk by chunk. The file is not fsynced: a restarted server builds the broadcast again
from its checkpoint.

The round opens before the encode ends (``start_broadcast``): a download sends each chunk
as soon as it is encoded, so the encode runs beside the sites' downloads instead of in
front of them. Where the link is the bottleneck that hides it (at 10 M parameters behind
a 1 Gbit/s link, 0.04-0.06 s of a 0.5 s round); on this 2-core machine at 100 M, where
the CPU is, the round takes as long either way. The round plan names the broadcast by its
``identity``: the stream digest of the float32 master it is the image of, known before
any chunk is encoded (XXH3 reads the master at 25 GB/s) and the same after a server
restart, which encodes the same master into the same bytes, so a site carries on with
the chunks it has. The broadcast's own stream digest comes in the download's trailer, as
it does for an upload whose site casts its delta while it sends it.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import structlog

from dvla.common.atomic import pwrite_all
from dvla.common.chunkwire import CodecDecl, SerializedChunk, chunk_message_parts
from dvla.common.codec import (
    ChunkEncoder,
    EncodedChunk,
    StreamDigest,
    StreamFormat,
    ordered_map,
)
from dvla.common.delta_codecs import BlockCodec
from dvla.common.tensors import f32_to_bf16_bits

log = structlog.get_logger("dvla.server")


class BroadcastFailed(RuntimeError):
    """The encode of a round's broadcast stopped (it failed, or it was cancelled): what a
    download waiting for its next chunk gets instead."""


class BroadcastImage:
    """A round's encoded broadcast, complete or still being encoded.

    ``index`` holds (file offset, message length, frame offset in it, frame length, raw
    xxh3-64) of each chunk encoded so far and ``chunks`` yields them in order, waiting
    for those still to come. ``sha256``,
    ``wire_bytes`` and ``seconds`` are final once ``done``."""

    def __init__(
        self,
        round: int,
        path: Path,
        fmt: StreamFormat,
        identity: bytes,
        codec: BlockCodec | None = None,
    ) -> None:
        self.round = round
        self.path = path
        self.fmt = fmt
        self.identity = identity
        self.codec = codec  # the broadcast codec (None: bfloat16)
        self.sha256 = b""
        self.wire_bytes = 0
        self.seconds = 0.0
        self.index: list[tuple[int, int, int, int, int]] = []
        self._cv = threading.Condition()
        self._done = False
        self._error: BaseException | None = None
        self._cancelled = False
        self._thread: threading.Thread | None = None

    @property
    def done(self) -> bool:
        return self._done

    @property
    def error(self) -> BaseException | None:
        return self._error

    @property
    def cancelled(self) -> bool:
        return self._cancelled

    def _entry(self, seq: int) -> tuple[int, int, int, int, int]:
        with self._cv:
            while len(self.index) <= seq and self._error is None:
                self._cv.wait()
            if len(self.index) <= seq:
                raise BroadcastFailed(f"round {self.round}'s broadcast: {self._error}")
            return self.index[seq]

    def chunks(self, start_seq: int = 0) -> Iterator[SerializedChunk]:
        """The chunk messages from ``start_seq`` on, each as soon as it is encoded."""
        with open(self.path, "rb", buffering=0) as f:
            for seq in range(start_seq, self.fmt.num_chunks):
                off, length, frame_at, frame_length, checksum = self._entry(seq)
                message = os.pread(f.fileno(), length, off)
                if len(message) != length:
                    raise BroadcastFailed(
                        f"round {self.round}'s broadcast file is cut short at chunk {seq}"
                    )
                raw_off, raw_len = self.fmt.chunk_span(seq)
                yield SerializedChunk(
                    seq,
                    raw_off,
                    raw_len,
                    checksum,
                    message,
                    frame_at,
                    frame_length,
                    _declaration(self.codec, raw_len),
                )

    def wait(self) -> bytes:
        """The stream digest, once the last chunk is encoded (raises BroadcastFailed)."""
        with self._cv:
            while not self._done and self._error is None:
                self._cv.wait()
            if self._error is not None:
                raise BroadcastFailed(f"round {self.round}'s broadcast: {self._error}")
            return self.sha256

    def cancel(self, wait: bool = True) -> None:
        """Stop the encode (its round closed before it ended); with ``wait``, until it has
        stopped: the master may be written once this returns."""
        with self._cv:
            if not self._done and self._error is None:
                self._cancelled = True
        if wait and self._thread is not None:
            self._thread.join()

    # The encoder's side.
    def _publish(self, entry: tuple[int, int, int, int, int]) -> None:
        with self._cv:
            self.index.append(entry)
            self._cv.notify_all()

    def _finish(self, sha256: bytes, wire_bytes: int, seconds: float) -> None:
        with self._cv:
            self.sha256, self.wire_bytes, self.seconds = sha256, wire_bytes, seconds
            self._done = True
            self._cv.notify_all()

    def _fail(self, err: BaseException) -> None:
        with self._cv:
            self._error = err
            self._cv.notify_all()


def _declaration(codec: BlockCodec | None, raw_length: int) -> CodecDecl:
    """What a chunk of ``raw_length`` bytes declares of its codec."""
    if codec is None:
        return ("", 0, 0)
    return (codec.name, codec.block, raw_length // codec.record_bytes)


def chunk_elements(fmt: StreamFormat, codec: BlockCodec | None) -> int:
    """Master elements each broadcast chunk covers: half its raw bytes in bfloat16,
    its records' blocks under a codec (the last chunk: what is left, padding aside)."""
    if codec is None:
        return fmt.chunk_size // 2
    return fmt.chunk_size // codec.record_bytes * codec.block


def master_identity(
    master: np.ndarray, fmt: StreamFormat, codec: BlockCodec | None = None
) -> bytes:
    """The stream digest of the float32 master, cut where the broadcast's chunks cut it
    (the elements each chunk covers, ``chunk_elements``): what a round plan names its
    broadcast by. Under a codec it is the digest of the exact master, not of its lossy
    records, so it too is known before any chunk is encoded."""
    flat = np.ascontiguousarray(master, dtype=np.float32).reshape(-1)
    per_chunk = chunk_elements(fmt, codec)
    d = StreamDigest()
    for a in range(0, max(flat.size, 1), per_chunk):
        d.update(memoryview(flat[a : a + per_chunk]).cast("B"))
    return d.digest()


def _coded_chunk(master: np.ndarray, codec: BlockCodec, fmt: StreamFormat, seq: int) -> memoryview:
    """Chunk ``seq`` of the codec stream: the records of the master's elements it covers
    (the last block padded with zeros; an empty master is one record of zeros)."""
    n_rec, start, stop = codec.chunk_span(seq, fmt.chunk_size, master.size)
    out = np.empty(n_rec * codec.record_bytes, dtype=np.uint8)
    codec.encode_padded(master[start:stop], out)
    return memoryview(out).cast("B")


def _encode(
    image: BroadcastImage, fd: int, master: np.ndarray, level: int | None, threads: int
) -> None:
    """Encode into ``fd`` (closed at the end), publishing each chunk once it is written."""
    fmt, codec = image.fmt, image.codec
    per_chunk = fmt.chunk_size // 2
    sha = StreamDigest()
    enc = ChunkEncoder(fmt, level)
    t0 = time.perf_counter()

    def one(seq: int) -> tuple[memoryview, EncodedChunk]:
        if image.cancelled:
            raise BroadcastFailed("cancelled: the round closed")
        if codec is not None:
            r = _coded_chunk(master, codec, fmt, seq)
        else:
            a = seq * per_chunk
            r = memoryview(f32_to_bf16_bits(master[a : a + per_chunk])).cast("B")
        return r, enc.encode(seq, r)

    try:
        pos = wire = 0
        for r, ch in ordered_map(one, range(fmt.num_chunks), threads):
            sha.update(r)  # the digest is of the raw stream, in order
            head, tail = chunk_message_parts(
                ch.seq,
                ch.raw_offset,
                ch.raw_length,
                len(ch.frame),
                ch.raw_xxh3_64,
                _declaration(codec, ch.raw_length),
            )
            parts = [head, ch.frame, tail]
            length = len(head) + len(ch.frame) + len(tail)
            done = os.pwritev(fd, parts, pos)
            if done < length:  # a short write: the rest, joined
                pwrite_all(fd, memoryview(b"".join(parts))[done:], pos + done)
            image._publish((pos, length, len(head), len(ch.frame), ch.raw_xxh3_64))
            pos += length
            wire += len(ch.frame)
        if os.fstat(fd).st_size > pos:
            os.ftruncate(fd, pos)
    finally:
        os.close(fd)
    image._finish(sha.digest(), wire, time.perf_counter() - t0)


def start_broadcast(
    master: np.ndarray,
    round: int,
    path: Path,
    fmt: StreamFormat,
    *,
    level: int | None,
    threads: int = 2,
    on_error: Callable[[BaseException], None] | None = None,
    codec: BlockCodec | None = None,
) -> BroadcastImage:
    """Start encoding ``master`` as round ``round``'s broadcast stream of ``fmt`` (the
    scope's ``broadcast`` format: bfloat16, so two bytes per element, or ``codec``'s
    records, ``transfer.broadcast_codec``) into ``path``
    (``StateLayout.broadcast_frames``: one file per parity of the round, rewritten in place:
    their page cache is reused, where a new file per round paid for fresh pages), on a
    thread of its own; return at once, the image's identity known.

    The master must not change until the image is done or cancelled. ``on_error`` hears
    of an encode that failed (not of one cancelled), on the encoder's thread."""
    if codec is None and (fmt.itemsize != 2 or fmt.total_raw_bytes != master.size * 2):
        raise ValueError(
            f"a broadcast of {master.size} parameters is {master.size * 2} bytes of "
            f"bfloat16; the format says {fmt.total_raw_bytes} bytes of {fmt.itemsize}-byte items"
        )
    if codec is not None and (
        fmt.itemsize != 1
        or fmt.total_raw_bytes != codec.stream_bytes(master.size)
        or fmt.chunk_size % codec.record_bytes
    ):
        raise ValueError(
            f"a {codec.name} broadcast of {master.size} parameters is "
            f"{codec.stream_bytes(master.size)} bytes in chunks of whole "
            f"{codec.record_bytes}-byte records; the format says {fmt.total_raw_bytes} bytes "
            f"in {fmt.chunk_size}-byte chunks of {fmt.itemsize}-byte items"
        )
    if codec is not None and codec.error_feedback:
        raise ValueError("a broadcast codec has no error feedback: each round codes the master")
    path.parent.mkdir(parents=True, exist_ok=True)
    image = BroadcastImage(round, path, fmt, master_identity(master, fmt, codec), codec)
    number = round
    # Opened here: a download may open the file as soon as this returns.
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)

    def run() -> None:
        try:
            _encode(image, fd, master, level, threads)
        except BaseException as err:  # every waiter hears of it
            image._fail(err)
            if not image.cancelled:
                log.error("broadcast.failed", round=number, error=str(err))
                if on_error is not None:
                    on_error(err)
            return
        log.info(
            "broadcast.encoded",
            round=number,
            seconds=float(f"{image.seconds:.3f}"),
            wire_bytes=image.wire_bytes,
        )

    image._thread = threading.Thread(target=run, name="dvla-broadcast", daemon=True)
    image._thread.start()
    return image
