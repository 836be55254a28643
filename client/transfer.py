"""Site side of the bulk transfers: download the global scope, upload an update.

Both directions resume: a broken download continues at the next chunk it lacks (the
received bytes and the running digest are kept, and spooled to disk so a restarted process
resumes too), and an upload restarts at the chunk the server says it holds. gRPC does not
retry client-streaming calls by itself. Both run over the site's transport
(``client/transport.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import structlog

from dvla.client.spool import DownloadSpool
from dvla.common.chunkwire import ChunkMessage
from dvla.common.codec import (
    ChunkEncoder,
    StreamDigest,
    StreamError,
    StreamFormat,
    StreamVerifier,
)
from dvla.common.delta_codecs import BlockCodec, CodecError
from dvla.common.pipeline import BufferPool, OrderedWorker
from dvla.common.streams import WIRE_DTYPES, check_codec_count, check_codec_name, wire_itemsize
from dvla.common.wire import format_from_pb, header_to_pb
from dvla.v1 import federation_pb2 as pb

if TYPE_CHECKING:
    from dvla.client.transport import SiteTransport

ENCODE_THREADS = 2
# Chunk buffers a download holds: one being decoded, the cast stage's queue, one being
# cast into the backend.
_CAST_DEPTH = 2
_BUFFERS = _CAST_DEPTH + 2
log = structlog.get_logger("dvla.client")
# Where a download's verified chunks go: (raw offset in bytes, raw bytes, valid only
# during the call).
Sink = Callable[[int, memoryview | bytes], None]
# The raw stream an upload sends: the whole buffer, or chunk ``seq``'s bytes on demand.
RawStream = memoryview | Callable[[int], memoryview | bytes]


@dataclass
class TransferStats:
    raw_bytes: int = 0
    wire_bytes: int = 0


class TransferError(RuntimeError):
    """A transfer failed in a way retrying the same bytes cannot fix."""


class GlobalDownload:
    """The global scope of one round, received chunk by chunk and resumable.

    Each verified chunk goes to ``sink(raw_offset, raw)`` (the site writes it into its
    backend's tensors) and to the spool; nothing holds the whole stream. With a ``spool``
    and the stream format the experiment implies, the chunks a killed process had
    received are fed to the sink from disk and the download asks only for the rest.

    Three threads share a chunk's work, in order: the gRPC thread receives, a decode
    stage checks, decompresses and spools it, a cast stage hands it to the sink. The
    cast is as heavy as the decode (per 4 MiB chunk on a loaded machine here: cast and
    write into a bench site's mapped model 20-24 ms, decode 13 ms, spool write 8-10 ms),
    so with a stage each they can run on two cores where a site has them.

    Under a lossy broadcast codec (``codec``, ``transfer.broadcast_codec``) the stream is
    the codec's records: the header must say ``uint8``, each chunk must declare the
    experiment's codec, block size and its record count, and its records must pass the
    codec's check before they are spooled or reach the sink (which decodes them). A
    chunk that breaks this raises TransferError, not a retry: the server would send the
    same bytes again.
    """

    def __init__(
        self,
        round: int,
        expected_sha256: bytes,
        sink: Sink,
        spool: DownloadSpool | None = None,
        fmt: StreamFormat | None = None,
        codec: BlockCodec | None = None,
    ) -> None:
        self.round = round
        self.codec = codec
        self.expected = expected_sha256
        self.sink = sink
        self.verifier: StreamVerifier | None = None
        self.stats = TransferStats()
        self.spool = spool
        self.resumed_from = 0  # chunks taken from the spool of an earlier process
        # Chunk buffers of the decode stage, made with the first chunk of a stream (its
        # format says their size); the cast stage gives each one back.
        self._pool: BufferPool | None = None
        self._cast: OrderedWorker | None = None
        if spool is not None and fmt is not None:
            self._start(fmt, spool.load(fmt))

    def _start(self, fmt: StreamFormat, spooled: Iterable[memoryview] = ()) -> None:
        digest = StreamDigest()
        chunks = 0
        for raw in spooled:
            self.sink(chunks * fmt.chunk_size, raw)
            digest.update(raw)
            chunks += 1
        self.verifier = StreamVerifier(fmt, chunks, digest)
        self.resumed_from = chunks
        if self.spool is not None:
            try:
                self.spool.open(fmt, chunks)
            except OSError as err:
                self._spool_failed(err)

    def _spool_append(self, raw_offset: int, raw: bytes, raw_xxh3_64: int) -> None:
        assert self.spool is not None
        try:
            self.spool.append(raw_offset, raw, raw_xxh3_64)
        except OSError as err:
            self._spool_failed(err)

    def _spool_failed(self, err: OSError) -> None:
        """The spool only speeds up a restart: when the disk refuses it, go on without."""
        log.warning("download.spool_failed", error=str(err))
        if self.spool is not None:
            self.spool.close()
        self.spool = None

    def run(
        self,
        transport: SiteTransport,
        site_id: str,
        token: str,
        messages: Iterator[Any] | None = None,
    ) -> None:
        """Receive (the rest of) the stream into the sink; ``messages``: a stream from
        its first chunk, already open (posted ahead of the round), instead of a new one."""
        start = self.verifier.next_seq if self.verifier else 0
        if messages is not None and start:
            raise ValueError("a download posted ahead streams from chunk 0")
        req = pb.DownloadRequest(
            site_id=site_id, session_token=token, round=self.round, start_seq=start
        )
        # Chunks are decoded on a worker and cast on another while this thread receives
        # the next one. The buffers are dealt afresh each time: a failed stream may leave
        # some with a stage that dropped its queue.
        self._pool = None
        self._cast = OrderedWorker(self._to_sink, depth=_CAST_DEPTH, name="dvla-cast")
        worker = OrderedWorker(self._chunk, name="dvla-download")
        try:
            for msg in transport.download(req) if messages is None else messages:
                item = msg.WhichOneof("item")
                if item == "header":
                    self._header(msg.header)
                elif item == "chunk":
                    if self.verifier is None:
                        raise StreamError("malformed", "download chunk before the stream header")
                    worker.put(msg.chunk)
                elif item == "trailer":
                    worker.finish()
                    self._cast.finish()
                    assert self.verifier is not None
                    t = msg.trailer
                    try:
                        self.verifier.finish(t.num_chunks, t.total_raw_bytes, t.sha256)
                    except StreamError:
                        self._reset()  # a bad whole: the retry starts from the first chunk
                        raise
                    if self.spool is not None:
                        self.spool.discard()  # the round's delta is spooled from here on
                    return
            worker.finish()
            self._cast.finish()
        finally:
            worker.close()  # first: it feeds the cast stage
            self._cast.close()
        raise StreamError("stream_incomplete", "download stream ended without a trailer")

    def _chunk(self, c: Any) -> None:
        """Decode stage: check and decompress chunk ``c``, spool it, pass it on."""
        assert self.verifier is not None and self._cast is not None
        fmt = self.verifier.fmt
        _, length = fmt.chunk_span(min(c.seq, fmt.num_chunks - 1))
        if self._pool is None:
            self._pool = BufferPool(_BUFFERS, fmt.chunk_size)
        pool = self._pool
        buf = pool.take()
        # Decoded into a buffer of the pool (a refused chunk is re-sent), then handed on:
        # the sink's writes are final only once the stream digest matches, and a stream
        # that fails it is received again from chunk 0, overwriting them.
        try:
            if self.codec is not None:
                self._check_declaration(c)
            raw = self.verifier.accept(
                c.seq,
                c.raw_offset_bytes,
                c.raw_length_bytes,
                c.frame,
                c.raw_xxh3_64,
                out=memoryview(buf)[:length],
            )
            if self.codec is not None:
                self._check_records(c, raw)
            if self.spool is not None:
                self._spool_append(c.raw_offset_bytes, raw, c.raw_xxh3_64)
        except BaseException:
            pool.give(buf)
            raise
        self.stats.raw_bytes += len(raw)
        self.stats.wire_bytes += len(c.frame)
        # ``raw`` is ``buf`` or, uncompressed, a view of the frame the item holds.
        self._cast.put((c.raw_offset_bytes, raw, buf))

    def _check_declaration(self, c: Any) -> None:
        """Chunk ``c`` declares the experiment's codec and block size (before it is read)."""
        assert self.codec is not None
        decl = (c.codec, c.codec_block_size, c.codec_scales)
        try:
            check_codec_name(self.codec, decl, "broadcast")
        except StreamError as err:
            raise self._refused(c.seq, err, err.reason) from None

    def _check_records(self, c: Any, raw: memoryview | bytes) -> None:
        """Chunk ``c``'s records, verified against its checksum: as many as it declares,
        each one decodable (a scale NaN, Inf or negative would poison the global)."""
        codec = self.codec
        assert codec is not None
        try:
            check_codec_count(codec, c.seq, len(raw), c.codec_scales)
            codec.check(np.frombuffer(raw, np.uint8), c.raw_offset_bytes // codec.record_bytes)
        except (StreamError, CodecError) as err:
            raise self._refused(c.seq, err, err.reason) from None

    def _refused(self, seq: int, err: Exception, reason: str) -> TransferError:
        return TransferError(f"round {self.round}'s broadcast chunk {seq}: {err} ({reason})")

    def _to_sink(self, item: tuple[int, memoryview | bytes, bytearray]) -> None:
        """Cast stage: the chunk into the backend, in stream order; its buffer goes back."""
        raw_offset, raw, buf = item
        assert self._pool is not None  # made by the decode stage before it passed buf on
        try:
            self.sink(raw_offset, raw)
        finally:
            self._pool.give(buf)

    def _reset(self) -> None:
        self.verifier = None
        if self.spool is not None:
            self.spool.discard()

    def _header(self, h: pb.StreamHeader) -> None:
        fmt, dtype = format_from_pb(h)
        want = "uint8" if self.codec is not None else WIRE_DTYPES["broadcast"]
        if dtype != want:
            raise TransferError(
                f"server broadcast dtype {dtype}; this experiment's broadcast is "
                + (
                    f"{self.codec.name} records, uint8 (transfer.broadcast_codec)"
                    if self.codec is not None
                    else "bfloat16 (no transfer.broadcast_codec)"
                )
            )
        if self.expected and h.sha256 != self.expected:
            raise TransferError("the broadcast digest differs from the round plan's")
        if self.verifier is None:
            self._start(fmt)
        elif fmt != self.verifier.fmt:
            raise TransferError("the broadcast changed format between resumed streams")


def upload_messages(
    *,
    site_id: str,
    token: str,
    round: int,
    kind: str,
    raw: RawStream,
    sha256: bytes | Callable[[], bytes],
    fmt: StreamFormat,
    level: int | None,
    start_seq: int,
    num_samples: int,
    num_episodes: int,
    metrics: dict[str, float],
    stats: TransferStats | None = None,
    threads: int = ENCODE_THREADS,
    wire_dtype: str | None = None,
    on_sent: Callable[[], None] | None = None,
    codec: BlockCodec | None = None,
    secagg: pb.SecAggDealt | None = None,
) -> Iterator[pb.UploadRequest | ChunkMessage]:
    """The messages of one upload stream: open, chunks ``start_seq..`` of ``raw``, trailer.

    ``wire_dtype``: what the open declares (None: the kind's, common/streams.WIRE_DTYPES);
    tests declare another to see the server refuse it.

    ``sha256`` is the stream digest, or a callable that gives it once the last chunk is
    out (a delta uploaded as it is cast): the open then carries none, and the trailer's
    digest is the one the server checks the stream against.

    ``on_sent`` is called once the transport has taken the trailer, before the server's
    answer (the site sends its next long poll then).

    ``codec``: the delta's lossy codec (raw holds its records); each chunk declares it,
    its block size and its scale count.

    ``secagg``: what the site deals with a masked delta (secure aggregation), in the open.
    """
    if kind not in ("initial", "delta"):
        raise ValueError(f"upload kind {kind!r}; valid: initial, delta")
    wire_dtype = wire_dtype or ("uint8" if codec is not None else WIRE_DTYPES[kind])
    if wire_itemsize(wire_dtype) != fmt.itemsize:
        raise ValueError(f"{wire_dtype} is not {fmt.itemsize}-byte elements")
    kind_pb = pb.PAYLOAD_KIND_INITIAL if kind == "initial" else pb.PAYLOAD_KIND_DELTA
    yield pb.UploadRequest(
        open=pb.UploadOpen(
            site_id=site_id,
            session_token=token,
            round=round,
            kind=kind_pb,
            stream=header_to_pb(fmt, wire_dtype, sha256 if isinstance(sha256, bytes) else b""),
            start_seq=start_seq,
            num_samples=num_samples,
            num_episodes=num_episodes,
            metrics=metrics,
            secagg=secagg,
        )
    )
    enc = ChunkEncoder(fmt, level)
    chunks = (
        enc.encode_buffer(raw, start_seq, threads=threads)
        if isinstance(raw, memoryview)
        else enc.encode_lazy(raw, start_seq, threads=threads)
    )
    for ch in chunks:
        decl = (
            ("", 0, 0)
            if codec is None
            else (codec.name, codec.block, ch.raw_length // codec.record_bytes)
        )
        yield ChunkMessage(ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64, *decl)
        if stats is not None:
            stats.raw_bytes += ch.raw_length
            stats.wire_bytes += len(ch.frame)
    digest = sha256 if isinstance(sha256, bytes) else sha256()
    yield pb.UploadRequest(
        trailer=pb.StreamTrailer(
            num_chunks=fmt.num_chunks, total_raw_bytes=fmt.total_raw_bytes, sha256=digest
        )
    )
    if on_sent is not None:  # the transport asked for a message past the trailer
        on_sent()


def upload(
    transport: SiteTransport,
    *,
    stats: TransferStats,
    timeout_s: float | None = None,
    **stream: Any,
) -> pb.UploadResponse:
    """Send one upload stream (see upload_messages); return the server's answer."""
    resp: pb.UploadResponse = transport.upload(upload_messages(stats=stats, **stream), timeout_s)
    return resp
