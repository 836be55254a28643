"""What a peer claims is bounded before anything is spent on it (issue 13, items 1 and 4).

Each test here failed on the code before the change: a 4 GiB scratch buffer sized from a
chunk's claimed length, bytes after a zstd frame ignored, a quadratic duplicate check, a
shape that overflows 64 bits raising later, a site id with a trailing newline accepted.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zstandard

from dvla.common.codec import ChunkEncoder, StreamError, StreamFormat, stream_digest
from dvla.common.peer_text import echo
from dvla.common.tensors import MAX_NUMEL, MAX_TENSORS, Manifest, TensorSpec, f32_to_bf16_bits
from dvla.server.sites import FederationError, SiteRegistry, check_site_id
from dvla.server.uploads import UploadSession

CHUNK = 4096
FMT = StreamFormat("zstd_byte_shuffle", CHUNK, 2, 3 * CHUNK)


def _session(tmp: Path) -> tuple[UploadSession, list]:  # type: ignore[type-arg]
    data = f32_to_bf16_bits(np.linspace(-1, 1, FMT.total_raw_bytes // 2, dtype=np.float32))
    chunks = list(ChunkEncoder(FMT).encode_buffer(memoryview(data).cast("B")))
    sess = UploadSession(
        tmp / "round-000001", "site-a", 1, "delta", FMT, stream_digest(data, CHUNK), "bfloat16"
    )
    return sess, chunks


def test_a_claimed_4_gib_chunk_allocates_nothing(tmp_path: Path) -> None:
    sess, chunks = _session(tmp_path)
    c = chunks[0]
    tracemalloc.start()
    try:
        with pytest.raises(StreamError) as err:
            sess.accept(0, 0, 2**32 - 1, b"\x28\xb5\x2f\xfd", c.raw_xxh3_64)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert err.value.reason == "chunk_span"
    assert peak < 1 << 20, f"refusing the chunk allocated {peak} bytes"
    assert sess._buf is None


def test_decode_buffer_is_one_chunk_and_freed_between_streams(tmp_path: Path) -> None:
    sess, chunks = _session(tmp_path)
    c = chunks[0]
    sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)
    assert sess._buf is not None and len(sess._buf) == CHUNK
    sess.release_buffer()
    assert sess._buf is None


def test_bytes_after_the_zstd_frame_are_refused(tmp_path: Path) -> None:
    sess, chunks = _session(tmp_path)
    c = chunks[0]
    with pytest.raises(StreamError, match="followed by other bytes") as err:
        sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame + b"\0" * 8, c.raw_xxh3_64)
    assert err.value.reason == "bad_frame"
    two = c.frame + zstandard.ZstdCompressor().compress(b"x")
    with pytest.raises(StreamError, match="followed by other bytes"):
        sess.accept(c.seq, c.raw_offset, c.raw_length, two, c.raw_xxh3_64)
    sess.accept(c.seq, c.raw_offset, c.raw_length, c.frame, c.raw_xxh3_64)  # still usable


def test_uncompressed_frame_must_be_exactly_the_chunk(tmp_path: Path) -> None:
    fmt = StreamFormat("none", CHUNK, 2, CHUNK)
    sess = UploadSession(tmp_path / "r", "site-a", 1, "delta", fmt, b"\0" * 32, "bfloat16")
    with pytest.raises(StreamError) as err:
        sess.accept(0, 0, CHUNK, b"\0" * (CHUNK + 1), 0)
    assert err.value.reason == "chunk_too_large"


def test_duplicate_names_are_found_in_one_pass() -> None:
    n = 25_000
    specs = [TensorSpec(f"t{i}", (2,), "float32") for i in range(n)]
    specs.append(TensorSpec(f"t{n - 1}", (2,), "float32"))
    with pytest.raises(ValueError, match="twice"):
        Manifest.of(specs)


@pytest.mark.parametrize(
    ("shape", "says"),
    [
        ((10**6, 10**6), "more than"),  # a 4 TB spool before
        ((2**63, 2**63), "has dimension"),  # overflowed 64 bits after the state changed
        ((-1,), "has dimension"),
        (tuple([1] * 9), "rank 9"),
    ],
)
def test_shapes_are_bounded(shape: tuple[int, ...], says: str) -> None:
    with pytest.raises(ValueError, match=says):
        Manifest.of([TensorSpec("w", shape, "float32")])


def test_total_elements_are_bounded_across_tensors() -> None:
    half = MAX_NUMEL // 2 + 1
    with pytest.raises(ValueError, match="more than"):
        Manifest.of([TensorSpec("a", (half,), "float32"), TensorSpec("b", (half,), "float32")])


def test_tensor_count_and_names_are_bounded() -> None:
    with pytest.raises(ValueError, match=f"more than {MAX_TENSORS}"):
        Manifest.of(TensorSpec(f"t{i}", (1,), "float32") for i in range(MAX_TENSORS + 1))
    for bad in ("", "x" * 600, "a\nb"):
        with pytest.raises(ValueError, match="printable characters"):
            Manifest.of([TensorSpec(bad, (1,), "float32")])


@pytest.mark.parametrize("site_id", ["site-0\n", "site 0", "-site", "x" * 65, "x" * 100_000, ""])
def test_site_ids_must_match_whole(site_id: str) -> None:
    with pytest.raises(FederationError) as err:
        check_site_id(site_id)
    assert err.value.reason == "bad_site_id"
    assert len(str(err.value)) < 300  # the id is echoed cut, not whole
    reg = SiteRegistry(60.0)
    with pytest.raises(FederationError):
        reg.register(site_id, 0.0)
    assert not reg.sites


def test_echo_cuts_long_strings() -> None:
    assert echo("abc") == "'abc'"
    cut = echo("x" * 10_000)
    assert cut.endswith("(10000 characters)") and len(cut) < 120
