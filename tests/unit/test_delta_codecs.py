"""The lossy delta codecs: their records, their error bounds, what check() refuses, and the
server's fold of quantized spools (decoded block by block, no float32 copy per site)."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from dvla.common.config import FedAvgConfig, MedianConfig, parse_config
from dvla.common.delta_codecs import NF4_CODE, AbsmaxCodec, BlockCodec, CodecError, TopKCodec
from dvla.common.streams import codec_format, scope_format, wire_dtype_of
from dvla.common.tensors import Manifest, TensorSpec, bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server.aggregate import BLOCK_ELEMS, SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy

INT8 = AbsmaxCodec("int8", 256, True, bits=8)
INT4 = AbsmaxCodec("int4", 256, True, bits=4)
NF4 = AbsmaxCodec("nf4", 64, True, bits=4, nf4=True)
TOPK = TopKCodec("topk", 4096, True, fraction=0.01)
CODECS = [INT8, INT4, NF4, TOPK]


def _code(codec: BlockCodec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rec = np.empty(codec.stream_bytes(x.size), np.uint8)
    codec.encode_padded(x, rec)
    dec = codec.decode(rec, np.empty(codec.records(x.size) * codec.block, np.float32))
    return rec, dec[: x.size]


def _delta(n: int, seed: int = 0, scale: float = 0.02) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal(n) * scale).astype(np.float32)


def test_record_sizes_are_what_the_docs_say() -> None:
    assert (INT8.record_bytes, INT4.record_bytes, NF4.record_bytes) == (260, 132, 36)
    assert (TOPK.k, TOPK.record_bytes) == (41, 164)  # ceil(0.01 x 4096) offsets + values
    assert INT8.stream_bytes(1000) == 4 * 260  # the last block padded
    assert INT8.stream_bytes(0) == 260  # an empty scope is one record, like one chunk
    fmt = codec_format(parse_config(_exp("int8")).transfer, INT8, 10_000)
    assert fmt.chunk_size % 260 == 0 and fmt.total_raw_bytes == 40 * 260
    assert fmt.compression == "zstd" and fmt.itemsize == 1


@pytest.mark.parametrize("codec", [INT8, INT4], ids=lambda c: c.name)
def test_absmax_codes_within_half_a_step(codec: AbsmaxCodec) -> None:
    x = _delta(10_000)
    _, dec = _code(codec, x)
    top = (1 << (codec.bits - 1)) - 1
    pad = np.zeros(codec.records(x.size) * codec.block, np.float32)
    pad[: x.size] = x
    absmax = np.abs(pad.reshape(-1, codec.block)).max(axis=1)
    step = np.repeat(absmax / top, codec.block)[: x.size]
    assert (np.abs(dec - x) <= step / 2 * (1 + 1e-5)).all()
    # The largest element of each block is exact up to float32's rounding.
    assert np.allclose(np.abs(dec).reshape(-1)[: x.size].max(), np.abs(x).max(), rtol=1e-6)


def test_nf4_picks_the_nearest_code() -> None:
    x = _delta(4096, seed=3)
    _, dec = _code(NF4, x)
    absmax = np.repeat(np.abs(x.reshape(-1, 64)).max(axis=1), 64)
    nearest = NF4_CODE[np.abs(x[:, None] / absmax[:, None] - NF4_CODE[None, :]).argmin(axis=1)]
    assert np.allclose(dec, nearest * absmax, rtol=1e-6, atol=0)


def test_topk_keeps_the_largest_magnitudes_of_each_block_as_bf16() -> None:
    x = _delta(3 * 4096 + 100, seed=1)
    rec, dec = _code(TOPK, x)
    kept = dec != 0
    for b in range(4):
        blk, got = x[b * 4096 : (b + 1) * 4096], kept[b * 4096 : (b + 1) * 4096]
        want = np.argsort(-np.abs(blk))[: min(TOPK.k, blk.size)]
        assert set(np.flatnonzero(got)) == set(want)
    assert np.array_equal(dec[kept], bf16_bits_to_f32(f32_to_bf16_bits(x[kept])))
    TOPK.check(rec)


@pytest.mark.parametrize("codec", CODECS, ids=lambda c: c.name)
def test_zero_tiny_and_huge_blocks_decode_finite(codec: BlockCodec) -> None:
    for x in (
        np.zeros(4096, np.float32),
        np.full(4096, 1e-40, np.float32),  # subnormal
        np.full(4096, 3.3e38, np.float32) * np.tile([1, -1], 2048).astype(np.float32),
    ):
        rec, dec = _code(codec, x)
        codec.check(rec)
        assert np.isfinite(dec).all()
        if not x.any():
            assert not dec.any()


@pytest.mark.parametrize(
    "codec",
    [INT8, INT4, NF4, TopKCodec("topk", 4096, True, fraction=0.25)],
    ids=lambda c: c.name,
)
def test_error_feedback_carries_what_a_round_dropped(codec: BlockCodec) -> None:
    """Coding delta + residual and keeping the rest: after R rounds of the same delta, the
    decoded sum is R x delta less one residual, so the error stays bounded (EF) while
    without it the same error repeats every round (top-k at 1% needs ~100 rounds to
    flush a block; at 25% 20 rounds show it)."""
    x = _delta(8192, seed=2)
    residual = np.zeros_like(x)
    sent = np.zeros_like(x)
    for _ in range(20):
        e = x + residual
        _, dec = _code(codec, e)
        residual = e - dec
        sent += dec
    ef_err = np.linalg.norm(sent - 20 * x)
    _, once = _code(codec, x)
    plain_err = np.linalg.norm(20 * once - 20 * x)
    assert ef_err <= np.linalg.norm(residual) * 1.0001 + 1e-6
    assert ef_err < plain_err / 5


def test_check_refuses_a_bad_scale_and_bad_offsets() -> None:
    rec, _ = _code(INT8, _delta(512))
    for bad in (np.nan, np.inf, -1.0):
        r = rec.copy()
        r[260:264] = np.frombuffer(np.float32(bad).tobytes(), np.uint8)
        with pytest.raises(CodecError, match="record 1 has scale") as info:
            INT8.check(r)
        assert info.value.reason == "codec_scale"
    rec, _ = _code(TOPK, _delta(4096))
    offsets = rec.view(np.uint16)[: TOPK.k]
    for change, why in (
        (lambda o: o.__setitem__(3, o[2]), "repeats an offset"),
        (lambda o: o.__setitem__(slice(2, 4), o[2:4][::-1].copy()), "repeats an offset"),
        (lambda o: o.__setitem__(-1, 4096), "names offset 4096"),
    ):
        r = rec.copy()
        change(r.view(np.uint16)[: TOPK.k])
        with pytest.raises(CodecError, match=why) as info:
            TOPK.check(r)
        assert info.value.reason == "codec_index"
    r = rec.copy()
    r.view(np.uint16)[TOPK.k] = 0x7FC0  # a NaN value
    with pytest.raises(CodecError) as info:
        TOPK.check(r)
    assert info.value.reason == "nonfinite"
    assert offsets.size == TOPK.k


def _exp(codec: str | dict, broadcast: str = "bf16") -> dict:
    return {
        "name": "t",
        "backend": {"name": "numpy"},
        "transfer": {"delta_codec": codec, "broadcast_codec": broadcast},
    }


def test_the_experiment_spells_each_stream_and_its_wire_dtype() -> None:
    t = parse_config(_exp({"name": "int4", "block_size": 1024})).transfer
    m = Manifest([TensorSpec("w", (3000,), "float32")])
    assert (wire_dtype_of(t, "delta"), wire_dtype_of(t, "broadcast")) == ("uint8", "bfloat16")
    assert scope_format(t, m, "delta").total_raw_bytes == 3 * (4 + 512)
    assert scope_format(t, m, "broadcast").total_raw_bytes == 6000
    assert scope_format(t, m, "initial").total_raw_bytes == 12000
    dumped = parse_config(_exp("int8")).model_dump(mode="json")["transfer"]
    assert dumped["delta_codec"] == {"name": "int8", "block_size": 256, "error_feedback": True}
    assert "broadcast_codec" not in dumped  # the default is left out: old hashes stand
    bc = parse_config(_exp("bf16", broadcast="int8")).transfer.broadcast_codec
    assert bc.error_feedback is False  # the broadcast never feeds back


def _spools(tmp: Path, codec: BlockCodec, deltas: dict[str, np.ndarray]) -> list[SpooledUpdate]:
    out = []
    for i, (site, d) in enumerate(deltas.items()):
        rec = np.empty(codec.stream_bytes(d.size), np.uint8)
        codec.encode_padded(d, rec)
        p = tmp / f"{site}.rec"
        rec.tofile(p)
        out.append(SpooledUpdate(site, p, 10.0 + i, codec))
    return out


@pytest.mark.parametrize("codec", CODECS, ids=lambda c: c.name)
def test_the_fold_of_quantized_spools_is_the_fold_of_their_decoded_values(
    tmp_path: Path, codec: BlockCodec
) -> None:
    n = BLOCK_ELEMS * 2 + 777  # three fold blocks, the last not a whole codec block
    deltas = {f"site-{i}": _delta(n, seed=10 + i) for i in range(3)}
    ups = _spools(tmp_path, codec, deltas)
    master = _delta(n, seed=99, scale=1.0)
    want = master.copy()
    total = sum(u.weight for u in ups)
    acc = np.zeros(n, np.float32)
    for u, d in zip(ups, deltas.values(), strict=True):
        _, dec = _code(codec, d)
        acc += dec * np.float32(u.weight / total)
    want += acc
    aggregate(master, list(reversed(ups)), build_strategy(FedAvgConfig()), {}, round=1)
    assert np.allclose(master, want, rtol=0, atol=1e-6)
    # A robust aggregator sees the decoded rows too.
    med = _delta(n, seed=99, scale=1.0)
    aggregate(med, ups, build_strategy(MedianConfig()), {}, round=1)
    rows = np.stack([_code(codec, d)[1] for d in deltas.values()])
    assert np.allclose(med, _delta(n, seed=99, scale=1.0) + np.median(rows, axis=0), atol=1e-6)


def test_a_quantized_fold_holds_no_float32_copy_of_any_site(tmp_path: Path) -> None:
    """32 sites of 1 M elements: their float32 copies would be 128 MB; the fold's own
    allocations stay a few fold blocks."""
    n = 1 << 20
    d = _delta(n)
    rec = np.empty(INT8.stream_bytes(n), np.uint8)
    INT8.encode_padded(d, rec)
    ups = []
    for i in range(32):
        p = tmp_path / f"s{i:02d}.rec"
        rec.tofile(p)
        ups.append(SpooledUpdate(f"site-{i:02d}", p, 1.0, INT8))
    master = np.zeros(n, np.float32)
    tracemalloc.start()
    try:
        aggregate(master, ups, build_strategy(FedAvgConfig()), {}, round=1)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"the fold allocated {peak / 2**20:.1f} MiB at its peak"
    _, dec = _code(INT8, d)
    assert np.allclose(master, dec, atol=1e-6)
