"""The site's chunk-by-chunk scope stream equals the whole-array casts it replaced, byte
for byte: the float32 initial stream and its digest, the bf16 global written into the
backend, and the bf16 delta spooled chunk by chunk."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.client.scope_stream import ScopeStream
from dvla.client.spool import Spool
from dvla.common.codec import stream_digest
from dvla.common.config import NumpyBackendConfig
from dvla.common.delta_codecs import AbsmaxCodec
from dvla.common.streams import scope_format
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits, flatten_f32, unflatten

# Chunks of 40 bytes (10 float32, 20 bf16 elements) cut across tensors, an empty tensor
# included, and the last chunk is short.
SHAPES = [[7, 3], [0], [5], [13, 2], [1], [9]]
CHUNK = 40
# Under the config's 4 KiB floor on purpose: chunks cut across tensors (StreamSettings).
TRANSFER = SimpleNamespace(compression="none", chunk_size_bytes=CHUNK)


def _backend(site: str = "site-0") -> NumpyBackend:
    return NumpyBackend(NumpyBackendConfig(name="numpy", shapes=SHAPES, lr=0.3), site_id=site)


def test_pieces_cover_the_stream_in_order() -> None:
    b = _backend()
    s = ScopeStream(b.manifest(), b, CHUNK)
    total = b.manifest().numel
    for start in range(total):
        for stop in range(start, total + 1):
            got = [(n, a, z, at) for n, a, z, at in s.pieces(start, stop)]
            assert sum(z - a for _, a, z, _ in got) == stop - start
            assert all(z > a for _, a, z, _ in got)  # the empty tensor never shows
            assert [at for *_, at in got] == list(
                np.cumsum([0] + [z - a for _, a, z, _ in got])[:-1]
            )


def test_initial_stream_and_digest_equal_the_flat_scope() -> None:
    b = _backend()
    s = ScopeStream(b.manifest(), b, CHUNK)
    flat = flatten_f32(b.manifest(), b.get_scope())
    fmt = scope_format(TRANSFER, b.manifest(), "initial")
    joined = b"".join(bytes(s.f32_chunk(q)) for q in range(fmt.num_chunks))
    assert joined == flat.tobytes()
    assert s.f32_digest() == s.f32_digest(threads=2) == stream_digest(flat, CHUNK)


def test_global_written_chunk_by_chunk_equals_set_scope() -> None:
    ref, b = _backend(), _backend()
    rng = np.random.default_rng(1)
    glob = rng.standard_normal(ref.manifest().numel, dtype=np.float32)
    bits = f32_to_bf16_bits(glob)
    ref.set_scope(unflatten(ref.manifest(), bf16_bits_to_f32(bits)))
    s = ScopeStream(b.manifest(), b, CHUNK)
    raw = bits.tobytes()
    for off in range(0, len(raw), CHUNK):
        s.write_global(off, memoryview(raw)[off : off + CHUNK])
    b.scope_received()
    got, want = b.get_scope(), ref.get_scope()
    assert all(got[k].tobytes() == want[k].tobytes() for k in want)


def test_a_codec_global_is_decoded_into_the_backend_chunk_by_chunk() -> None:
    """A lossy broadcast's records (transfer.broadcast_codec), two a chunk, cut across
    tensors and padded in the last block, land as the decoded float32 global, and the
    delta is taken against it as against a global set whole."""
    shapes = [[100, 3], [0], [170], [41]]  # 511 elements: 8 blocks of 64, the last short
    cfg = NumpyBackendConfig(name="numpy", shapes=shapes, lr=0.3)
    ref, b = NumpyBackend(cfg, site_id="s"), NumpyBackend(cfg, site_id="s")
    codec = AbsmaxCodec("int8", 64, False, bits=8)
    n = ref.manifest().numel
    glob = np.random.default_rng(3).standard_normal(n, dtype=np.float32)
    records = np.empty(codec.stream_bytes(n), np.uint8)
    codec.encode_padded(glob, records)
    decoded = codec.decode(records, np.empty(codec.records(n) * 64, np.float32))[:n]
    ref.set_scope(unflatten(ref.manifest(), decoded))
    s = ScopeStream(b.manifest(), b, CHUNK)
    step = 2 * codec.record_bytes
    for off in range(0, records.size, step):
        s.write_global_records(codec, off, memoryview(records)[off : off + step])
    got, want = b.get_scope(), ref.get_scope()
    assert all(got[k].tobytes() == want[k].tobytes() for k in want)
    assert np.abs(decoded - glob).max() <= np.abs(glob).max() / 127
    b.scope_received()
    b.train(TrainPlan(1, 2, {}))
    ref.scope_received()
    ref.train(TrainPlan(1, 2, {}))
    for name, arr in want.items():  # local - the decoded global, in float32
        size = arr.size
        assert b.read_delta(name, 0, size).tobytes() == ref.read_delta(name, 0, size).tobytes()


@pytest.mark.parametrize("threads", [1, 2])
def test_spooled_delta_equals_the_whole_array_cast(tmp_path: Path, threads: int) -> None:
    b = _backend("site-1")
    res = b.train(TrainPlan(1, local_steps=3))
    assert res.delta is not None
    want = f32_to_bf16_bits(flatten_f32(b.manifest(), dict(res.delta)))
    s = ScopeStream(b.manifest(), b, CHUNK)
    fmt = scope_format(TRANSFER, b.manifest(), "delta")
    assert b"".join(bytes(s.delta_chunk(q)) for q in range(fmt.num_chunks)) == want.tobytes()
    sp = Spool(tmp_path, CHUNK).put(
        1,
        fmt,
        s.delta_chunk,
        global_sha256="00",
        num_samples=1,
        num_episodes=0,
        metrics={},
        threads=threads,
    )
    assert sp.path.read_bytes() == want.tobytes()
    assert sp.sha256 == stream_digest(want, CHUNK).hex()
    assert b"".join(sp.read_chunk(fmt, q) for q in range(fmt.num_chunks)) == want.tobytes()
    again = Spool(tmp_path, CHUNK).get(1)  # what a restarted site finds
    assert again is not None and again.sha256 == sp.sha256


def test_an_empty_scope_is_one_empty_chunk() -> None:
    b = NumpyBackend(NumpyBackendConfig(name="numpy", shapes=[[0]]), site_id="s")
    s = ScopeStream(b.manifest(), b, CHUNK)
    assert s.f32_digest() == stream_digest(b"", CHUNK)
    assert bytes(s.delta_chunk(0)) == b""
