"""The site's download spool: a restarted process resumes a download from disk, of the
bf16 broadcast or of a lossy broadcast codec's records; and a codec broadcast's chunks
must declare the experiment's codec."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dvla.client.spool import DownloadSpool
from dvla.client.transfer import GlobalDownload, TransferError
from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, stream_digest
from dvla.common.delta_codecs import AbsmaxCodec, BlockCodec
from dvla.common.wire import header_to_pb
from dvla.v1 import federation_pb2 as pb

FMT = StreamFormat("zstd", 4096, 2, 5 * 4096 + 1000)  # 6 chunks, the last one short
RAW = (
    np.random.default_rng(0)
    .integers(0, 1 << 16, FMT.total_raw_bytes // 2, dtype=np.uint16)
    .tobytes()
)
SHA = stream_digest(RAW, FMT.chunk_size)


@dataclass(frozen=True)
class Broadcast:
    """What the server sends: a format, its raw stream and the codec of its records."""

    fmt: StreamFormat
    raw: bytes
    dtype: str = "bfloat16"
    codec: BlockCodec | None = None

    @property
    def sha(self) -> bytes:
        return stream_digest(self.raw, self.fmt.chunk_size)

    def declares(self, raw_length: int) -> dict[str, object]:
        c = self.codec
        if c is None:
            return {}
        return {
            "codec": c.name,
            "codec_block_size": c.block,
            "codec_scales": raw_length // c.record_bytes,
        }


BF16 = Broadcast(FMT, RAW)
INT8 = AbsmaxCodec("int8", 256, False, bits=8)
_N = 6 * 15 * 256 - 1000  # 15 records a chunk, 6 chunks, the last short and padded
_RECORDS = np.empty(INT8.stream_bytes(_N), np.uint8)
INT8.encode_padded(np.random.default_rng(2).standard_normal(_N).astype(np.float32), _RECORDS)
CODED = Broadcast(
    StreamFormat("zstd", 15 * INT8.record_bytes, 1, INT8.stream_bytes(_N)),
    _RECORDS.tobytes(),
    "uint8",
    INT8,
)


class Stub:
    """A site transport downloading a broadcast (RAW by default) from ``start_seq``:
    ``stop_after`` chunks, then the stream ends. ``declare``: what each chunk declares of
    its codec instead of the broadcast's own."""

    def __init__(
        self,
        stop_after: int | None = None,
        bc: Broadcast = BF16,
        declare: dict[str, object] | None = None,
    ) -> None:
        self.stop_after = stop_after
        self.bc = bc
        self.declare = declare
        self.starts: list[int] = []

    def download(self, req: pb.DownloadRequest) -> Iterator[pb.DownloadResponse]:
        bc, fmt = self.bc, self.bc.fmt
        self.starts.append(req.start_seq)
        yield pb.DownloadResponse(header=header_to_pb(fmt, bc.dtype, bc.sha))
        chunks = ChunkEncoder(fmt).encode_buffer(memoryview(bc.raw), req.start_seq)
        for n, c in enumerate(chunks):
            if self.stop_after is not None and n == self.stop_after:
                return
            yield pb.DownloadResponse(
                chunk=pb.Chunk(
                    seq=c.seq,
                    raw_offset_bytes=c.raw_offset,
                    raw_length_bytes=c.raw_length,
                    frame=c.frame,
                    raw_xxh3_64=c.raw_xxh3_64,
                    **(bc.declares(c.raw_length) if self.declare is None else self.declare),
                )
            )
        yield pb.DownloadResponse(
            trailer=pb.StreamTrailer(
                num_chunks=fmt.num_chunks, total_raw_bytes=fmt.total_raw_bytes, sha256=bc.sha
            )
        )


class Sink:
    """Where the site's backend would take the chunks: here one buffer."""

    def __init__(self, fmt: StreamFormat = FMT) -> None:
        self.buf = bytearray(fmt.total_raw_bytes)
        self.chunks = 0

    def __call__(self, raw_offset: int, raw: memoryview | bytes) -> None:
        self.buf[raw_offset : raw_offset + len(raw)] = raw
        self.chunks += 1


def _download(tmp: Path, sink: Sink | None = None, bc: Broadcast = BF16) -> GlobalDownload:
    spool = DownloadSpool(tmp, 3, bc.sha)
    return GlobalDownload(3, bc.sha, sink or Sink(bc.fmt), spool, bc.fmt, bc.codec)


@pytest.mark.parametrize("bc", [BF16, CODED], ids=["bf16", "int8"])
def test_a_new_process_resumes_from_the_spooled_chunks(tmp_path: Path, bc: Broadcast) -> None:
    first = _download(tmp_path, bc=bc)
    with pytest.raises(StreamError, match="without a trailer"):
        first.run(Stub(stop_after=4, bc=bc), "s", "t")  # type: ignore[arg-type]
    # The process dies here; a new one finds four whole chunks on disk.
    stub = Stub(bc=bc)
    sink = Sink(bc.fmt)
    again = _download(tmp_path, sink, bc)
    assert again.resumed_from == 4
    again.run(stub, "s", "t")  # type: ignore[arg-type]
    assert stub.starts == [4] and bytes(sink.buf) == bc.raw
    assert again.stats.raw_bytes == bc.fmt.total_raw_bytes - 4 * bc.fmt.chunk_size
    # Once complete, only the data file stays (reused by the next round), and no
    # checksum file vouches for it any more.
    assert [p.name for p in tmp_path.iterdir()] == ["global.bf16"]


def test_a_torn_or_corrupt_spool_keeps_only_whole_chunks(tmp_path: Path) -> None:
    first = _download(tmp_path)
    with pytest.raises(StreamError):
        first.run(Stub(stop_after=4), "s", "t")  # type: ignore[arg-type]
    spool = DownloadSpool(tmp_path, 3, SHA)
    with open(spool.sums, "ab") as f:
        f.write(b"\1\2\3")  # a checksum torn by the kill
    with open(spool.data, "r+b") as f:
        f.seek(2 * 4096 + 10)
        f.write(b"\xff\xff")  # chunk 2 damaged: chunks 0 and 1 are still good
    chunks = [bytes(c) for c in spool.load(FMT)]
    assert len(chunks) == 2
    assert b"".join(chunks) == RAW[: 2 * 4096]


def test_another_round_or_broadcast_starts_afresh(tmp_path: Path) -> None:
    first = _download(tmp_path)
    with pytest.raises(StreamError):
        first.run(Stub(stop_after=3), "s", "t")  # type: ignore[arg-type]
    other = DownloadSpool(tmp_path, 4, SHA)  # round 4: round 3's checksums go
    assert list(other.load(FMT)) == []
    assert [p.name for p in tmp_path.iterdir()] == ["global.bf16"]  # data kept for reuse


@pytest.mark.parametrize(
    ("declare", "reason"),
    [
        ({}, "codec_mismatch"),  # no codec: a bf16 chunk's declaration
        ({"codec": "int4", "codec_block_size": 256, "codec_scales": 15}, "codec_mismatch"),
        ({"codec": "int8", "codec_block_size": 64, "codec_scales": 15}, "codec_block_size"),
        ({"codec": "int8", "codec_block_size": 256, "codec_scales": 14}, "codec_count"),
    ],
)
def test_a_broadcast_chunk_that_declares_another_codec_is_refused(
    tmp_path: Path, declare: dict[str, object], reason: str
) -> None:
    sink = Sink(CODED.fmt)
    dl = _download(tmp_path, sink, CODED)
    with pytest.raises(TransferError, match=f"chunk 0: .*\\({reason}\\)"):
        dl.run(Stub(bc=CODED, declare=declare), "s", "t")  # type: ignore[arg-type]
    # Nothing of it reached the backend or the spool.
    assert sink.chunks == 0 and list(DownloadSpool(tmp_path, 3, CODED.sha).load(CODED.fmt)) == []


def test_a_broadcast_record_with_a_bad_scale_is_refused(tmp_path: Path) -> None:
    raw = bytearray(CODED.raw)
    at = 2 * CODED.fmt.chunk_size + INT8.record_bytes  # chunk 2's second record
    raw[at : at + 4] = np.array([np.nan], np.float32).tobytes()
    bad = Broadcast(CODED.fmt, bytes(raw), "uint8", INT8)
    sink = Sink(bad.fmt)
    with pytest.raises(TransferError, match=r"chunk 2: record 31 .*\(codec_scale\)"):
        _download(tmp_path, sink, bad).run(Stub(bc=bad), "s", "t")  # type: ignore[arg-type]
    assert sink.buf[: 2 * bad.fmt.chunk_size] == bad.raw[: 2 * bad.fmt.chunk_size]
    assert sink.chunks == 2


@pytest.mark.parametrize(("bc", "site"), [(BF16, INT8), (CODED, None)], ids=["bf16", "uint8"])
def test_a_broadcast_of_another_dtype_than_the_experiment_says_is_refused(
    tmp_path: Path, bc: Broadcast, site: BlockCodec | None
) -> None:
    dl = GlobalDownload(3, bc.sha, Sink(bc.fmt), None, None, site)
    with pytest.raises(TransferError, match=f"server broadcast dtype {bc.dtype}; "):
        dl.run(Stub(bc=bc), "s", "t")  # type: ignore[arg-type]
