"""The chunk codec on its own: round trips and every way a stream can be wrong."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest
import xxhash
import zstandard

from dvla.common.codec import (
    COMPRESSIONS,
    ChunkEncoder,
    StreamError,
    StreamFormat,
    StreamVerifier,
    decode_chunk,
    file_digest,
    stream_digest,
)


def _roundtrip(data: bytes, fmt: StreamFormat) -> bytes:
    enc = ChunkEncoder(fmt)
    ver = StreamVerifier(fmt)
    out = bytearray(fmt.total_raw_bytes)
    for ch in enc.encode_buffer(memoryview(data), threads=2):
        raw = ver.accept(ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64)
        out[ch.raw_offset : ch.raw_offset + len(raw)] = raw
    ver.finish(fmt.num_chunks, fmt.total_raw_bytes, stream_digest(data, fmt.chunk_size))
    return bytes(out)


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("chunk_size", [4, 8, 4096, 65536])
@pytest.mark.parametrize("nbytes", [0, 2, 4094, 4096, 4098, 100_002])
def test_random_bytes_round_trip(compression, chunk_size, nbytes) -> None:  # type: ignore[no-untyped-def]
    if nbytes // max(chunk_size, 1) > 5000:
        pytest.skip("too many chunks for a unit test")
    data = os.urandom(nbytes)
    fmt = StreamFormat(compression, chunk_size, 2, nbytes)
    assert _roundtrip(data, fmt) == data


@pytest.mark.parametrize("dtype", [np.float32, np.float16, np.uint16, np.int64])
@pytest.mark.parametrize("shape", [(), (1,), (3, 5, 7), (1000, 3)])
def test_random_tensors_round_trip(dtype, shape) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(0)
    a = (rng.standard_normal(shape) * 100).astype(dtype)
    data = a.tobytes()
    item = 4 if a.itemsize >= 4 else 2
    fmt = StreamFormat("zstd_byte_shuffle", 1024, item, len(data))
    back = np.frombuffer(_roundtrip(data, fmt), dtype=dtype).reshape(shape)
    assert np.array_equal(back, a)


def _chunks(n: int = 10):  # type: ignore[no-untyped-def]
    data = os.urandom(n * 1024)
    fmt = StreamFormat("zstd", 1024, 2, len(data))
    return fmt, list(ChunkEncoder(fmt).encode_buffer(memoryview(data))), data


def _feed(fmt, chunks):  # type: ignore[no-untyped-def]
    ver = StreamVerifier(fmt)
    for c in chunks:
        ver.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
    return ver


def test_missing_chunk_is_a_gap() -> None:
    fmt, chunks, _ = _chunks()
    with pytest.raises(StreamError, match="expected 3: gap") as e:
        _feed(fmt, chunks[:3] + chunks[4:])
    assert e.value.reason == "chunk_gap"


def test_duplicated_chunk_is_rejected() -> None:
    fmt, chunks, _ = _chunks()
    with pytest.raises(StreamError, match="duplicate") as e:
        _feed(fmt, [*chunks[:3], chunks[2]])
    assert e.value.reason == "chunk_duplicate"


def test_reordered_chunks_are_rejected() -> None:
    fmt, chunks, _ = _chunks()
    with pytest.raises(StreamError, match="out of order"):
        _feed(fmt, [chunks[1], chunks[0]])


def test_corrupt_frame_fails_checksum_or_frame() -> None:
    fmt, chunks, _ = _chunks()
    c = chunks[0]
    raw = zstandard.ZstdDecompressor().decompress(c.frame)
    flipped = bytes([raw[0] ^ 1]) + raw[1:]
    frame = zstandard.ZstdCompressor(write_content_size=True).compress(flipped)
    ver = StreamVerifier(fmt)
    with pytest.raises(StreamError, match=r"checksum \(XXH3-64\) mismatch") as e:
        ver.accept(0, c.raw_offset, c.raw_length, frame, c.raw_xxh3_64)
    assert e.value.reason == "bad_checksum"
    assert ver.next_seq == 0  # nothing committed: the site can resend chunk 0
    with pytest.raises(StreamError, match=r"not a zstd frame|corrupt"):
        ver.accept(0, c.raw_offset, c.raw_length, b"\x00" * 64, c.raw_xxh3_64)


def test_zstd_bomb_is_refused_before_decompression() -> None:
    fmt, _, _ = _chunks()
    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * (64 << 20))
    assert len(bomb) < 1024 + 64 * 1024  # small on the wire
    with pytest.raises(StreamError, match="declares 67108864 bytes") as e:
        StreamVerifier(fmt).accept(0, 0, 1024, bomb, xxhash.xxh3_64_intdigest(b"\0" * 1024))
    assert e.value.reason == "decompressed_size"
    no_size = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * 1024)
    with pytest.raises(StreamError, match="declares"):
        StreamVerifier(fmt).accept(0, 0, 1024, no_size, xxhash.xxh3_64_intdigest(b"\0" * 1024))


def test_wrong_span_and_oversized_frame() -> None:
    fmt, chunks, _ = _chunks()
    c = chunks[1]
    ver = StreamVerifier(fmt, start_seq=1)
    with pytest.raises(StreamError, match="claims offset"):
        ver.accept(1, 0, c.raw_length, c.frame, c.raw_xxh3_64)
    with pytest.raises(StreamError, match="frame is") as e:
        ver.accept(1, c.raw_offset, c.raw_length, b"x" * (2 << 20), c.raw_xxh3_64)
    assert e.value.reason == "chunk_too_large"


def test_trailer_must_match_the_stream() -> None:
    fmt, chunks, data = _chunks()
    ver = _feed(fmt, chunks)
    with pytest.raises(StreamError, match="does not match"):
        ver.finish(fmt.num_chunks, fmt.total_raw_bytes, stream_digest(b"other", fmt.chunk_size))
    with pytest.raises(StreamError, match="trailer says"):
        ver.finish(fmt.num_chunks + 1, fmt.total_raw_bytes, stream_digest(data, fmt.chunk_size))
    short = _feed(fmt, chunks[:-1])
    with pytest.raises(StreamError, match="ended after 9 of 10"):
        short.finish(fmt.num_chunks, fmt.total_raw_bytes, stream_digest(data, fmt.chunk_size))
    ver.finish(fmt.num_chunks, fmt.total_raw_bytes, stream_digest(data, fmt.chunk_size))


def test_resumed_stream_continues_from_next_chunk() -> None:
    fmt, chunks, data = _chunks()
    ver = _feed(fmt, chunks[:4])
    with pytest.raises(StreamError):
        ver.accept(
            chunks[2].seq,
            chunks[2].raw_offset,
            chunks[2].raw_length,
            chunks[2].frame,
            chunks[2].raw_xxh3_64,
        )
    for c in chunks[4:]:
        ver.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
    ver.finish(fmt.num_chunks, fmt.total_raw_bytes, stream_digest(data, fmt.chunk_size))


def test_format_validation() -> None:
    with pytest.raises(ValueError, match="multiple of 4"):
        StreamFormat("zstd", 1001, 2, 100)
    with pytest.raises(ValueError, match="whole number"):
        StreamFormat("zstd", 1024, 4, 6)
    with pytest.raises(ValueError, match="valid"):
        StreamFormat("lz4", 1024, 2, 6)  # type: ignore[arg-type]


@pytest.mark.parametrize("nbytes", [0, 1, 4095, 4096, 4097, 3 * 4096])
def test_stream_digest_is_a_sha256_hash_list_of_xxh3_128_chunk_digests(nbytes, tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = np.random.default_rng(nbytes).bytes(nbytes)
    h = hashlib.sha256()
    for off in range(0, max(1, nbytes), 4096):
        h.update(xxhash.xxh3_128_digest(data[off : off + 4096]))
    assert stream_digest(data, 4096) == h.digest()
    (tmp_path / "spool").write_bytes(data)
    assert file_digest(tmp_path / "spool", 4096) == h.digest()
    # The chunking is part of the digest: every party uses the experiment's chunk size.
    if nbytes > 4096:
        assert stream_digest(data, 8192) != h.digest()


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_a_chunk_decodes_into_the_buffer_given(compression) -> None:  # type: ignore[no-untyped-def]
    data = np.random.default_rng(1).integers(0, 1 << 16, 3000, dtype=np.uint16).tobytes()
    fmt = StreamFormat(compression, 8192, 2, len(data))
    (ch,) = list(ChunkEncoder(fmt).encode_buffer(memoryview(data)))
    out = bytearray(len(data) + 8)
    view = memoryview(out)[4 : 4 + len(data)]  # an odd-aligned slice of a larger buffer
    got = decode_chunk(fmt, 0, ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64, view)
    assert bytes(got) == data and bytes(out[4 : 4 + len(data)]) == data
    assert out[:4] == bytes(4) and out[-4:] == bytes(4)
