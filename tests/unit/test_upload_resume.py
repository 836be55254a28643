"""An unfinished upload session carried over a server restart: what is on disk decides
where the site resumes, and the resumed stream commits the same bytes and digest."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, stream_digest
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.uploads import UploadSession, resume_sessions

CHUNK = 4096
FMT = StreamFormat("zstd_byte_shuffle", CHUNK, 2, 10 * CHUNK + 1000)  # 11 chunks


@pytest.fixture()
def delta() -> np.ndarray:
    n = FMT.total_raw_bytes // 2
    return f32_to_bf16_bits(np.random.default_rng(0).standard_normal(n, dtype=np.float32))


def _chunks(data: np.ndarray):  # type: ignore[no-untyped-def]
    return list(ChunkEncoder(FMT).encode_buffer(memoryview(data).cast("B")))


def _session(tmp: Path, data: np.ndarray) -> UploadSession:
    sha = stream_digest(data, CHUNK)
    return UploadSession(tmp / "round-000003", "site-a", 3, "delta", FMT, sha, "bfloat16")


def _feed(sess: UploadSession, chunks, start: int, stop: int) -> None:  # type: ignore[no-untyped-def]
    for c in chunks[start:stop]:
        sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)


def _resume(tmp: Path, fmt: StreamFormat = FMT, skip: set[str] | None = None):  # type: ignore[no-untyped-def]
    return resume_sessions(tmp / "round-000003", "delta", fmt, skip or set())


def test_resumed_session_carries_on_and_commits_the_same_stream(
    tmp_path: Path, delta: np.ndarray
) -> None:
    chunks = _chunks(delta)
    _feed(_session(tmp_path, delta), chunks, 0, 6)  # the server dies here
    got = _resume(tmp_path)
    sess = got["site-a"]
    assert sess.committed_chunks == 6
    assert sess.wire_bytes == sum(len(c.frame) for c in chunks[:6])
    _feed(sess, chunks, 6, len(chunks))
    path = sess.finish(FMT.num_chunks, FMT.total_raw_bytes, stream_digest(delta, CHUNK))
    assert path.read_bytes() == delta.tobytes()
    assert sess.wire_bytes == sum(len(c.frame) for c in chunks)
    sess.forget()
    assert not list((tmp_path / "round-000003").glob("site-a.delta.*"))


def test_resume_stops_at_the_first_chunk_not_on_disk(tmp_path: Path, delta: np.ndarray) -> None:
    chunks = _chunks(delta)
    sess = _session(tmp_path, delta)
    _feed(sess, chunks, 0, 8)
    with open(sess.path, "r+b") as f:  # chunk 4's data lost (a machine crash)
        f.seek(4 * CHUNK + 10)
        f.write(b"\xff\xff")
    sums = sess.sums_path.read_bytes()
    sess.sums_path.write_bytes(sums + sums[:5])  # and a cut-off entry at the end
    sess = _resume(tmp_path)["site-a"]
    assert sess.committed_chunks == 4
    assert len(sess.sums_path.read_bytes()) == 4 * 12
    _feed(sess, chunks, 4, len(chunks))  # the site re-sends from chunk 4 and it commits
    sess.finish(FMT.num_chunks, FMT.total_raw_bytes, stream_digest(delta, CHUNK))
    assert sess.path.read_bytes() == delta.tobytes()


def test_resumed_session_still_refuses_a_chunk_out_of_order(
    tmp_path: Path, delta: np.ndarray
) -> None:
    chunks = _chunks(delta)
    _feed(_session(tmp_path, delta), chunks, 0, 3)
    sess = _resume(tmp_path)["site-a"]
    with pytest.raises(StreamError, match="out of order"):
        _feed(sess, chunks, 2, 3)


def test_other_format_or_committed_site_is_dropped(tmp_path: Path, delta: np.ndarray) -> None:
    chunks = _chunks(delta)
    _feed(_session(tmp_path, delta), chunks, 0, 3)
    other = StreamFormat("none", CHUNK, 2, FMT.total_raw_bytes)  # the config changed
    assert _resume(tmp_path, other) == {}
    assert not list((tmp_path / "round-000003").glob("*.open.json"))
    _feed(_session(tmp_path, delta), chunks, 0, 3)
    assert _resume(tmp_path, skip={"site-a"}) == {}  # already committed
    assert not list((tmp_path / "round-000003").glob("site-a.delta.sums"))


def test_aborted_session_leaves_nothing_to_resume(tmp_path: Path, delta: np.ndarray) -> None:
    sess = _session(tmp_path, delta)
    _feed(sess, _chunks(delta), 0, 2)
    sess.abort()
    assert _resume(tmp_path) == {}
