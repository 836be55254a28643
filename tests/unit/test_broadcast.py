"""The round's broadcast: encoded on a thread of its own, read while it is encoded."""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import numpy as np
import pytest

from dvla.common.codec import StreamFormat, StreamVerifier, stream_digest
from dvla.common.delta_codecs import AbsmaxCodec
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server import broadcast as bc
from dvla.v1 import federation_pb2 as pb

CHUNK = 64 * 1024  # bytes of bfloat16: 32 Ki parameters a chunk


def _fmt(n: int) -> StreamFormat:
    return StreamFormat("zstd_byte_shuffle", CHUNK, 2, 2 * n)


def _master(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(n).astype(np.float32)


def _built(master: np.ndarray, path: Path, fmt: StreamFormat) -> bc.BroadcastImage:
    """An image encoded to its last chunk."""
    image = bc.start_broadcast(master, 3, path, fmt, level=None)
    image.wait()
    return image


def _hold_all_but_the_first(monkeypatch: pytest.MonkeyPatch, master: np.ndarray) -> threading.Event:
    """The encoder casts the first chunk at once and every later one once the event is set."""
    go = threading.Event()
    cast = bc.f32_to_bf16_bits

    def held(x: np.ndarray) -> np.ndarray:
        if x.ctypes.data != master.ctypes.data:
            assert go.wait(10)
        return cast(x)

    monkeypatch.setattr(bc, "f32_to_bf16_bits", held)
    return go


def _decode(image: bc.BroadcastImage) -> tuple[np.ndarray, bytes]:
    """What a site gets: every chunk checked and decoded, and the stream's digest."""
    v = StreamVerifier(image.fmt)
    out = bytearray()
    for ch in image.chunks():
        raw = v.accept(ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64)
        out += raw
    return np.frombuffer(bytes(out), dtype=np.uint16), v.hasher.digest()


def test_the_broadcast_is_the_bf16_image_of_the_master_and_its_digest(tmp_path: Path) -> None:
    n = 5 * CHUNK // 2 + 123  # a short last chunk
    master = _master(n)
    image = _built(master, tmp_path / "frames.bin", _fmt(n))
    bits, digest = _decode(image)
    assert np.array_equal(bits, f32_to_bf16_bits(master))
    assert image.done and image.sha256 == digest == stream_digest(bits, CHUNK)
    chunks = list(image.chunks())
    assert image.wire_bytes == sum(len(ch.frame) for ch in chunks)
    # What a download sends is each chunk's message as the encode serialized it, the
    # bytes protobuf itself reads (and writes) for that chunk.
    for ch in chunks:
        msg = pb.DownloadResponse.FromString(ch.SerializeToString())
        assert msg.WhichOneof("item") == "chunk"
        c, want = msg.chunk, (ch.seq, ch.raw_offset, ch.raw_length, ch.raw_xxh3_64)
        assert (c.seq, c.raw_offset_bytes, c.raw_length_bytes, c.raw_xxh3_64) == want
        assert c.frame == bytes(ch.frame)
        assert pb.DownloadResponse(chunk=c).SerializeToString() == ch.SerializeToString()
    assert (tmp_path / "frames.bin").stat().st_size == sum(
        len(ch.SerializeToString()) for ch in chunks
    )
    assert np.allclose(bf16_bits_to_f32(bits), master, rtol=2**-8)


def test_the_identity_names_the_master_before_any_chunk_is_encoded(tmp_path: Path) -> None:
    n = 3 * CHUNK // 2
    fmt = _fmt(n)
    a, b = _master(n, 0), _master(n, 1)
    ident = bc.master_identity(a, fmt)
    assert ident == stream_digest(a, CHUNK * 2)  # the float32 master in 2x chunks
    assert ident == bc.master_identity(a.copy(), fmt)  # a restarted server: the same
    assert ident != bc.master_identity(b, fmt)
    image = _built(a, tmp_path / "f.bin", fmt)
    assert image.identity == ident


def test_a_download_takes_each_chunk_once_it_is_encoded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 4 * CHUNK // 2
    master = _master(n)
    go = _hold_all_but_the_first(monkeypatch, master)
    image = bc.start_broadcast(master, 1, tmp_path / "f.bin", _fmt(n), level=None, threads=1)
    got: queue.Queue[object] = queue.Queue()

    def read() -> None:
        try:
            for ch in image.chunks():
                got.put(ch.seq)
            got.put(image.wait())
        except BaseException as err:  # the test fails on what it gets
            got.put(err)

    threading.Thread(target=read, daemon=True).start()
    assert got.get(timeout=10) == 0  # the first chunk goes out while the rest is held
    assert not image.done and got.empty()
    go.set()
    assert [got.get(timeout=10) for _ in range(3)] == [1, 2, 3]
    assert got.get(timeout=10) == image.sha256 == stream_digest(f32_to_bf16_bits(master), CHUNK)


def test_a_cancelled_encode_stops_and_its_readers_hear_of_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 6 * CHUNK // 2
    master = _master(n)
    go = _hold_all_but_the_first(monkeypatch, master)
    errors: list[BaseException] = []
    image = bc.start_broadcast(
        master, 1, tmp_path / "f.bin", _fmt(n), level=None, threads=1, on_error=errors.append
    )
    chunks = image.chunks()
    assert next(chunks).seq == 0
    image.cancel(wait=False)  # the round closed: the encode stops at its next chunk
    go.set()
    image.cancel()  # returns once the encoder has stopped reading the master
    assert image.cancelled and not image.done
    assert isinstance(image.error, bc.BroadcastFailed)
    assert len(image.index) < image.fmt.num_chunks
    with pytest.raises(bc.BroadcastFailed):
        list(chunks)
    with pytest.raises(bc.BroadcastFailed):
        image.wait()
    assert errors == []  # a cancel is no failure


def test_a_failed_encode_fails_its_readers_and_is_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    n = 4 * CHUNK // 2
    master = _master(n)
    cast = bc.f32_to_bf16_bits
    third = master[2 * CHUNK // 2 :]

    def failing(x: np.ndarray) -> np.ndarray:
        if x.ctypes.data == third.ctypes.data:
            raise OSError(28, "No space left on device")
        return cast(x)

    monkeypatch.setattr(bc, "f32_to_bf16_bits", failing)
    errors: list[BaseException] = []
    image = bc.start_broadcast(
        master, 1, tmp_path / "f.bin", _fmt(n), level=None, threads=1, on_error=errors.append
    )
    seen = []
    with pytest.raises(bc.BroadcastFailed, match="No space left"):
        for ch in image.chunks():
            seen.append(ch.seq)
    assert seen == [0, 1]
    image.cancel()  # the encoder's thread has ended
    assert isinstance(image.error, OSError) and not image.cancelled
    assert len(errors) == 1 and errors[0] is image.error


def test_a_master_of_another_size_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bytes of bfloat16"):
        bc.start_broadcast(_master(10), 1, tmp_path / "f.bin", _fmt(11), level=None)


def test_a_codec_broadcast_is_the_records_of_the_master_each_chunk_declared(
    tmp_path: Path,
) -> None:
    codec = AbsmaxCodec("int8", 256, False, bits=8)
    n = 7 * 256 * 3 + 100  # seven records a chunk, a short last chunk, a padded last block
    fmt = StreamFormat("zstd", 7 * codec.record_bytes, 1, codec.stream_bytes(n))
    master = _master(n)
    image = bc.start_broadcast(master, 2, tmp_path / "f.bin", fmt, level=None, codec=codec)
    v = StreamVerifier(fmt)
    records = bytearray()
    for ch in image.chunks():
        c = pb.DownloadResponse.FromString(ch.SerializeToString()).chunk
        assert (c.codec, c.codec_block_size) == ("int8", 256)
        assert c.codec_scales == ch.codec[2] == ch.raw_length // codec.record_bytes
        records += v.accept(ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64)
    assert image.wait() == v.hasher.digest()
    want = np.empty(codec.stream_bytes(n), np.uint8)
    codec.encode_padded(master, want)  # the float32 master's records: no bf16 step
    assert bytes(records) == want.tobytes()
    decoded = codec.decode(np.frombuffer(bytes(records), np.uint8), np.empty(22 * 256, np.float32))
    assert np.abs(decoded[:n] - master).max() <= np.abs(master).max() / 127
    # The plan names it by the exact master, cut where its chunks cut it: 7 blocks each.
    assert image.identity == stream_digest(master, 7 * 256 * 4)
    # A restarted server codes the same master into the same records: the plan's name and
    # every chunk a site spooled still hold.
    again = bc.start_broadcast(master.copy(), 2, tmp_path / "g.bin", fmt, level=None, codec=codec)
    assert again.identity == image.identity and again.wait() == image.sha256
    assert [c.raw_xxh3_64 for c in again.chunks()] == [c.raw_xxh3_64 for c in image.chunks()]


def test_a_codec_broadcast_refuses_a_format_of_other_records(tmp_path: Path) -> None:
    codec = AbsmaxCodec("int8", 256, False, bits=8)
    fmt = StreamFormat("zstd", 1000, 1, codec.stream_bytes(512))  # not whole records
    with pytest.raises(ValueError, match="whole 260-byte records"):
        bc.start_broadcast(_master(512), 1, tmp_path / "f.bin", fmt, level=None, codec=codec)
