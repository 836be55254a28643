"""An update's norm summed as its upload lands (StreamingNorm) has the bits of the fold's
own pass over its spool (update_norms), whatever the chunk size; a stream not fed in order
(a resumed upload) leaves the norm to that pass."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.common.codec import ChunkEncoder, StreamFormat, stream_digest
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import BLOCK_ELEMS, SpooledUpdate, StreamingNorm, update_norms
from dvla.server.uploads import UploadSession, resume_sessions

NUMEL = 2 * BLOCK_ELEMS + 12_345  # the last fold block short


@pytest.fixture(scope="module")
def bits() -> np.ndarray:
    rng = np.random.default_rng(7)
    x = rng.standard_normal(NUMEL, dtype=np.float32) * np.float32(1e-3)
    x[5] = np.float32(3e19)  # its block's float32 dot overflows: summed in float64
    return f32_to_bf16_bits(x)


def _spool_norm(tmp: Path, bits: np.ndarray) -> float:
    path = tmp / "u.bf16"
    bits.tofile(path)
    return update_norms([SpooledUpdate("s", path, 1.0)], bits.size)[0]


@pytest.mark.parametrize("chunk", [4096, 3 * BLOCK_ELEMS // 2 + 7, BLOCK_ELEMS, NUMEL])
def test_streamed_norm_has_the_bits_of_the_spool_pass(
    tmp_path: Path, bits: np.ndarray, chunk: int
) -> None:
    s = StreamingNorm(bits.size)
    for a in range(0, bits.size, chunk):
        s.feed(a, bits[a : a + chunk])
    assert s.norm() == _spool_norm(tmp_path, bits)
    assert s.norm() == s.norm()  # asking twice does not fold the last block twice


def test_a_stream_out_of_order_or_short_gives_no_norm(bits: np.ndarray) -> None:
    skipped = StreamingNorm(bits.size)
    skipped.feed(0, bits[:4096])
    skipped.feed(8192, bits[8192:])  # a gap: a resumed stream's prefix is not here
    assert skipped.norm() is None
    short = StreamingNorm(bits.size)
    short.feed(0, bits[:-1])
    assert short.norm() is None


def test_a_known_norm_is_taken_without_reading_the_spool(tmp_path: Path) -> None:
    missing = tmp_path / "gone.bf16"  # update_norms would fail to open it
    assert update_norms([SpooledUpdate("s", missing, 1.0, norm=2.5)], 10) == [2.5]


CHUNK = 4096
FMT = StreamFormat("zstd_byte_shuffle", CHUNK, 2, 10 * CHUNK + 1000)


def test_an_upload_session_sums_its_norm_unless_it_was_resumed(tmp_path: Path) -> None:
    n = FMT.total_raw_bytes // 2
    delta = f32_to_bf16_bits(np.random.default_rng(1).standard_normal(n, dtype=np.float32))
    chunks = list(ChunkEncoder(FMT).encode_buffer(memoryview(delta).cast("B")))
    sha = stream_digest(delta, CHUNK)
    d = tmp_path / "round-000003"
    sess = UploadSession(d, "site-a", 3, "delta", FMT, sha, "bfloat16")
    for c in chunks[:4]:
        sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
    resumed = resume_sessions(d, "delta", FMT, set())["site-a"]  # as after a restart
    for c in chunks[4:]:
        sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
        resumed.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
    sess.finish(FMT.num_chunks, FMT.total_raw_bytes, sha)
    assert sess.norm == _spool_norm(tmp_path, delta)
    assert resumed.norm is None
