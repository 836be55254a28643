"""Fuzz: the lossy delta codecs' records, and codec chunks through the server's decoder and
upload session (issue 26). Whatever a peer sends, the answer is acceptance or a refusal
whose reason is one the fault model documents; never another exception, and never a
record that ``check`` accepts and ``decode`` turns into NaN or Inf."""

from __future__ import annotations

import fnmatch
import functools
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import event, example, given, settings
from hypothesis import strategies as st

from dvla.common.chunkwire import decode_upload_request, encode_chunk
from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, stream_digest
from dvla.common.delta_codecs import AbsmaxCodec, BlockCodec, CodecError, TopKCodec
from dvla.server.uploads import UploadSession

FAULT_MODEL = Path(__file__).parents[2] / "docs" / "explanation" / "fault-model.md"
_SECTION = FAULT_MODEL.read_text().split("## Refusal reasons")[1].split("\n## ")[0]
DOCUMENTED = frozenset(re.findall(r"`([a-z_*]+)`", _SECTION))
F32_MAX = float(np.finfo(np.float32).max)
BF16_MAX = 3.3895313892515355e38  # bf16's largest finite value

# Small blocks keep each example a few hundred bytes; the defaults' records are the same
# layout, longer (tests/unit/test_delta_codecs.py checks them at full size).
CODECS: list[BlockCodec] = [
    AbsmaxCodec("int8", 64, True, bits=8),
    AbsmaxCodec("int4", 64, True, bits=4),
    AbsmaxCodec("nf4", 64, True, bits=4, nf4=True),
    TopKCodec("topk", 64, True, fraction=0.1),  # k = 7: 28-byte records
]
_IDS = [c.name for c in CODECS]
N_RECORDS = 3


def _documented(reason: str) -> bool:
    return any(fnmatch.fnmatchcase(reason, r) for r in DOCUMENTED)


@functools.cache
def _record(codec: BlockCodec) -> st.SearchStrategy[bytes]:
    """One record: arbitrary bytes, or one laid out as the codec's with hostile fields."""
    anything = st.binary(min_size=codec.record_bytes, max_size=codec.record_bytes)
    if isinstance(codec, AbsmaxCodec):
        scale = st.floats(width=32) | st.sampled_from([F32_MAX, -0.0, 3.3762391e38, 2.98e38])
        codes = st.binary(min_size=codec.record_bytes - 4, max_size=codec.record_bytes - 4)
        laid_out = st.builds(lambda s, c: np.float32(s).tobytes() + c, scale, codes)
    else:
        assert isinstance(codec, TopKCodec)
        k = codec.k
        ascending = st.lists(
            st.integers(0, codec.block - 1), min_size=k, max_size=k, unique=True
        ).map(sorted)
        offsets = ascending | st.lists(st.integers(0, 2**16 - 1), min_size=k, max_size=k)
        values = st.lists(st.integers(0, 2**16 - 1), min_size=k, max_size=k)  # bf16 bits
        laid_out = st.builds(lambda o, v: np.array(o + v, np.uint16).tobytes(), offsets, values)
    return anything | laid_out


def _finite(codec: BlockCodec, raw: bytes, fill: float = 0.0) -> np.ndarray:
    """The float32 values ``raw`` holds (any exponent), a non-finite one read as ``fill``;
    top-k's held to bf16's range (past bf16's largest finite value a float32 rounds to
    Inf, refused as nonfinite as it is in a bf16 delta)."""
    x = np.frombuffer(raw[: len(raw) // 4 * 4], np.float32).copy()
    x[~np.isfinite(x)] = fill
    if isinstance(codec, TopKCodec):
        np.clip(x, -BF16_MAX, BF16_MAX, out=x)
    return x


def _encoded(codec: BlockCodec, raw: bytes) -> bytes:
    """The record an encoder writes for the block of values ``raw`` holds."""
    rec = np.empty(codec.record_bytes, np.uint8)
    codec.encode(_finite(codec, raw), rec)
    return rec.tobytes()


@functools.cache
def _mostly_honest_record(codec: BlockCodec) -> st.SearchStrategy[bytes]:
    block = st.binary(min_size=4 * codec.block, max_size=4 * codec.block)
    honest = block.map(lambda raw: _encoded(codec, raw))
    return honest | honest | _record(codec)


@functools.cache
def _records(codec: BlockCodec) -> st.SearchStrategy[bytes]:
    return st.lists(_record(codec), min_size=1, max_size=N_RECORDS).map(b"".join)


def _decodes_finite(codec: BlockCodec, records: np.ndarray) -> None:
    out = np.empty(records.size // codec.record_bytes * codec.block, np.float32)
    with np.errstate(over="raise", invalid="raise"):  # an overflow is a failure too
        got = codec.decode(records, out)
    assert got.dtype == np.float32 and np.isfinite(got).all()


@pytest.mark.parametrize("codec", CODECS, ids=_IDS)
@given(data=st.data())
def test_records_are_accepted_finite_or_refused(codec: BlockCodec, data: Any) -> None:
    raw = data.draw(_records(codec))
    rec = np.frombuffer(raw, np.uint8)
    try:
        codec.check(rec)
    except CodecError as err:
        assert err.reason in {"codec_scale", "codec_index", "nonfinite"} and str(err)
        assert _documented(err.reason)
        event(err.reason)
        return
    event("accepted")
    _decodes_finite(codec, rec)


@pytest.mark.parametrize("codec", CODECS[:2], ids=_IDS[:2])
@given(ulps=st.integers(-4, 4), code_at=st.integers(0, 63))
def test_the_code_no_encoder_writes_is_refused_exactly_where_it_overflows(
    codec: AbsmaxCodec, ulps: int, code_at: int
) -> None:
    # int8's -128 / int4's -8 beside a finite scale near float32's top decoded to -Inf
    # before the check knew of it; now a record is refused exactly when it would.
    top = (1 << (codec.bits - 1)) - 1
    scale = np.float32(F32_MAX / (top + 1) * top)
    toward = np.float32(np.inf if ulps > 0 else 0)
    for _ in range(abs(ulps)):
        scale = np.nextafter(scale, toward)
    rec = np.full(codec.record_bytes, 0x88 if codec.bits == 4 else 0, np.uint8)
    rec[:4] = np.array([scale], np.float32).view(np.uint8)
    at = 4 + code_at * codec.bits // 8
    # int4 packs element 2i in the low nibble, 2i + 1 in the high one (8: the code 0).
    rec[at] = 0x80 if codec.bits == 8 else (0x08 if code_at % 2 else 0x80)
    with np.errstate(over="ignore"):
        overflows = not np.isfinite(codec.decode(rec, np.empty(codec.block, np.float32))).all()
    try:
        codec.check(rec)
    except CodecError as err:
        assert err.reason == "codec_scale" and "no encoder writes" in str(err)
        assert overflows
        return
    assert not overflows


@functools.cache
def _values(codec: BlockCodec) -> st.SearchStrategy[bytes]:
    return st.binary(min_size=4, max_size=4 * N_RECORDS * codec.block)


@pytest.mark.parametrize("codec", CODECS, ids=_IDS)
@given(data=st.data())
def test_what_an_encoder_writes_is_always_accepted(codec: BlockCodec, data: Any) -> None:
    fill = data.draw(st.sampled_from([0.0, 1e-45, -F32_MAX]))
    x = _finite(codec, data.draw(_values(codec)), fill)
    rec = np.empty(codec.stream_bytes(x.size), np.uint8)
    codec.encode_padded(x, rec)
    codec.check(rec)
    _decodes_finite(codec, rec)


@functools.cache
def _names(codec: BlockCodec) -> st.SearchStrategy[str]:
    known = st.sampled_from([codec.name, codec.name, "", "int8", "int4", "nf4", "topk", "bf16"])
    return known | st.text(max_size=80)  # past 64 bytes the protobuf fallback decodes it


@functools.cache
def _counts(right: int) -> st.SearchStrategy[int]:
    return st.sampled_from([right, right, 0, right + 1, right - 1]) | st.integers(0, 2**32 - 1)


@functools.cache
def _blocks(codec: BlockCodec) -> st.SearchStrategy[int]:
    return st.sampled_from([codec.block, codec.block, 0, codec.block // 2]) | st.integers(
        0, 2**32 - 1
    )


@functools.cache
def _declarations(codec: BlockCodec, records: int) -> st.SearchStrategy[tuple[str, int, int]]:
    """What a chunk of ``records`` records declares: half the time the honest
    declaration, so that examples reach the records' own checks."""
    honest = (codec.name, codec.block, records)
    return st.just(honest) | st.tuples(_names(codec), _blocks(codec), _counts(records))


@pytest.fixture(scope="module")
def spool_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One round directory for every example: a session given up leaves only its slot,
    which the next one rewrites in place."""
    return tmp_path_factory.mktemp("codec") / "round-000001"


# Each example opens a session (its open.json is written atomically, fsynced): a fifth of
# the profile's examples keeps the default run short and `make fuzz` long.
@settings(max_examples=max(25, settings().max_examples // 5))
@pytest.mark.parametrize("codec", CODECS, ids=_IDS)
@given(data=st.data())
def test_codec_chunks_through_the_wire_and_the_session(
    spool_dir: Path, codec: BlockCodec, data: Any
) -> None:
    rb = codec.record_bytes
    # Three records in chunks of two: a full chunk and a short last one.
    fmt = StreamFormat("zstd", 2 * rb, 1, N_RECORDS * rb)
    raw = b"".join(data.draw(_mostly_honest_record(codec)) for _ in range(N_RECORDS))
    sess = UploadSession(
        spool_dir, "site-a", 1, "delta", fmt, stream_digest(raw, rb * 2), "uint8", codec=codec
    )
    try:
        for ch in ChunkEncoder(fmt).encode_buffer(memoryview(raw)):
            decl = data.draw(_declarations(codec, ch.raw_length // rb))
            wire = encode_chunk(
                ch.seq, ch.raw_offset, ch.raw_length, ch.frame, ch.raw_xxh3_64, decl
            )
            c = decode_upload_request(wire).chunk
            try:
                sess.accept(
                    c.seq,
                    c.raw_offset_bytes,
                    c.raw_length_bytes,
                    c.frame,
                    c.raw_xxh3_64,
                    None,
                    (c.codec, c.codec_block_size, c.codec_scales),
                )
            except StreamError as err:
                assert _documented(err.reason), err.reason
                assert len(str(err)) < 400
                event(f"chunk {ch.seq}: {err.reason}")
                break
            assert decl == (codec.name, codec.block, ch.raw_length // rb)
        done = sess.committed_chunks
        event(f"{done} of {fmt.num_chunks} chunks accepted")
        spooled = min(done * fmt.chunk_size, fmt.total_raw_bytes)
        fd = os.open(sess.path, os.O_RDONLY)
        try:
            kept = os.pread(fd, spooled, 0)
        finally:
            os.close(fd)
        assert kept == raw[:spooled]
        if spooled:  # what the session accepted, the fold decodes finite
            _decodes_finite(codec, np.frombuffer(kept, np.uint8))
    finally:
        sess.abort()


@example(b"")
@given(st.binary(max_size=64))
def test_a_codec_name_that_is_not_utf8_is_protobufs_refusal(name: bytes) -> None:
    # The hand decoder falls back to protobuf for a name it cannot read; protobuf refuses
    # a string field that is not UTF-8 (DecodeError) or hands it on to be refused.
    wire = _with_raw_name(name)
    try:
        msg = decode_upload_request(wire)
    except DecodeError:
        return
    assert msg.chunk.codec == name.decode()


def _with_raw_name(name: bytes) -> bytes:
    """A chunk message whose codec field holds ``name`` as it is, UTF-8 or not."""
    body = b"\x08\x00\x32" + bytes([len(name)]) + name
    return b"\x12" + bytes([len(body)]) + body
