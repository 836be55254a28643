"""Fuzz: every decoder of bytes a peer sends. Whatever arrives, the decoder answers with
a value or its own refusal (StreamError, a protobuf DecodeError), never another
exception, and never sizes memory from a claimed length."""

from __future__ import annotations

import contextlib
import tracemalloc
from pathlib import Path

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from hypothesis import example, given
from hypothesis import strategies as st

from dvla.common.chunkwire import ChunkMessage, decode_upload_request, encode_chunk
from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, decode_chunk, stream_digest
from dvla.common.wire import format_from_pb
from dvla.server.uploads import UploadSession
from dvla.v1 import federation_pb2 as pb

U64 = st.integers(0, 2**64 - 1)
U32 = st.integers(0, 2**32 - 1)
CHUNK = 4096
FMT = StreamFormat("zstd_byte_shuffle", CHUNK, 2, 3 * CHUNK - 6)
_DATA = np.arange(FMT.total_raw_bytes // 2, dtype=np.uint16)
_GOOD = list(ChunkEncoder(FMT).encode_buffer(memoryview(_DATA).cast("B")))


@given(st.binary(max_size=512))
@example(b"\x12\x05\x18\xff\xff\xff\xff\x0f")  # a ~10-byte chunk claiming a 4 GiB raw length
@example(b"\x12\x80\x80\x80\x80\x80\x80\x80\x80\x80\x01")  # an over-long varint
@example(b"\x12\x02\x22\x7f")  # a frame length past the message
def test_upload_messages_decode_or_refuse(data: bytes) -> None:
    try:
        msg = decode_upload_request(data)
    except DecodeError:
        return
    assert msg.WhichOneof("item") in (None, "open", "chunk", "trailer")


@given(U64, U64, U32, st.binary(max_size=256), U64)
def test_chunk_messages_round_trip(seq: int, off: int, length: int, frame: bytes, xx: int) -> None:
    got = decode_upload_request(encode_chunk(seq, off, length, frame, xx))
    assert isinstance(got, ChunkMessage)
    assert (got.seq, got.raw_offset_bytes, got.raw_length_bytes, bytes(got.frame)) == (
        seq,
        off,
        length,
        frame,
    )
    assert got.raw_xxh3_64 == xx
    assert pb.UploadRequest.FromString(encode_chunk(seq, off, length, frame, xx)).chunk.seq == seq


def _frames() -> st.SearchStrategy[bytes]:
    good = st.sampled_from([c.frame for c in _GOOD])
    return st.one_of(
        st.binary(max_size=2048),
        good,
        st.builds(lambda f, tail: f + tail, good, st.binary(min_size=1, max_size=16)),
        st.builds(lambda n: zstandard.ZstdCompressor().compress(b"\0" * n), st.integers(0, 10**6)),
    )


@given(st.integers(0, 5), U64, U32, _frames(), U64)
@example(0, 0, 2**32 - 1, b"\x28\xb5\x2f\xfd", 0)
@example(0, 0, CHUNK, _GOOD[0].frame + b"\0", _GOOD[0].raw_xxh3_64)
def test_chunks_decode_or_refuse_without_large_allocations(
    seq: int, off: int, length: int, frame: bytes, xx: int
) -> None:
    tracemalloc.start()
    try:
        try:
            raw = decode_chunk(FMT, 0, seq, off, length, frame, xx)
            assert len(raw) == length <= CHUNK
        except StreamError as err:
            assert err.reason
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * CHUNK + len(frame) + (1 << 16)


@given(
    st.lists(st.tuples(st.integers(0, 4), U64, U32, _frames(), U64), max_size=6),
)
def test_upload_sessions_accept_or_refuse(tmp_path_factory, chunks) -> None:  # type: ignore[no-untyped-def]
    tmp: Path = tmp_path_factory.mktemp("sess")
    sess = UploadSession(
        tmp / "round-000001", "site-a", 1, "delta", FMT, stream_digest(_DATA, CHUNK), "bfloat16"
    )
    try:
        for c in chunks:
            with contextlib.suppress(StreamError):
                sess.accept(*c)
            assert sess._buf is None or len(sess._buf) == CHUNK
        assert sess.committed_chunks <= FMT.num_chunks
    finally:
        sess.abort()


@given(
    st.builds(
        pb.StreamHeader,
        wire_dtype=st.integers(0, 5),
        compression=st.integers(0, 5),
        chunk_size_bytes=U32,
        total_raw_bytes=U64,
        num_chunks=U64,
        sha256=st.binary(max_size=40),
    )
)
def test_stream_headers_parse_or_refuse(h: pb.StreamHeader) -> None:
    try:
        fmt, dtype = format_from_pb(h)
    except ValueError:
        return
    assert fmt.chunk_size > 0 and dtype in ("float32", "bfloat16", "float16", "uint8")
