"""The site's download spool: a restarted process resumes a download from disk."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dvla.client.spool import DownloadSpool
from dvla.client.transfer import GlobalDownload
from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, stream_digest
from dvla.common.wire import header_to_pb
from dvla.v1 import federation_pb2 as pb

FMT = StreamFormat("zstd", 4096, 2, 5 * 4096 + 1000)  # 6 chunks, the last one short
RAW = (
    np.random.default_rng(0)
    .integers(0, 1 << 16, FMT.total_raw_bytes // 2, dtype=np.uint16)
    .tobytes()
)
SHA = stream_digest(RAW, FMT.chunk_size)


class Stub:
    """A site transport downloading RAW from ``start_seq``: ``stop_after`` chunks, then
    the stream ends."""

    def __init__(self, stop_after: int | None = None) -> None:
        self.stop_after = stop_after
        self.starts: list[int] = []

    def download(self, req: pb.DownloadRequest) -> Iterator[pb.DownloadResponse]:
        self.starts.append(req.start_seq)
        yield pb.DownloadResponse(header=header_to_pb(FMT, "bfloat16", SHA))
        for n, c in enumerate(ChunkEncoder(FMT).encode_buffer(memoryview(RAW), req.start_seq)):
            if self.stop_after is not None and n == self.stop_after:
                return
            yield pb.DownloadResponse(
                chunk=pb.Chunk(
                    seq=c.seq,
                    raw_offset_bytes=c.raw_offset,
                    raw_length_bytes=c.raw_length,
                    frame=c.frame,
                    raw_xxh3_64=c.raw_xxh3_64,
                )
            )
        yield pb.DownloadResponse(
            trailer=pb.StreamTrailer(
                num_chunks=FMT.num_chunks, total_raw_bytes=FMT.total_raw_bytes, sha256=SHA
            )
        )


class Sink:
    """Where the site's backend would take the chunks: here one buffer."""

    def __init__(self) -> None:
        self.buf = bytearray(FMT.total_raw_bytes)

    def __call__(self, raw_offset: int, raw: memoryview | bytes) -> None:
        self.buf[raw_offset : raw_offset + len(raw)] = raw


def _download(tmp: Path, sink: Sink | None = None) -> GlobalDownload:
    return GlobalDownload(3, SHA, sink or Sink(), DownloadSpool(tmp, 3, SHA), FMT)


def test_a_new_process_resumes_from_the_spooled_chunks(tmp_path: Path) -> None:
    first = _download(tmp_path)
    with pytest.raises(StreamError, match="without a trailer"):
        first.run(Stub(stop_after=4), "s", "t")  # type: ignore[arg-type]
    # The process dies here; a new one finds four whole chunks on disk.
    stub = Stub()
    sink = Sink()
    again = _download(tmp_path, sink)
    assert again.resumed_from == 4
    again.run(stub, "s", "t")  # type: ignore[arg-type]
    assert stub.starts == [4] and bytes(sink.buf) == RAW
    assert again.stats.raw_bytes == FMT.total_raw_bytes - 4 * 4096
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
