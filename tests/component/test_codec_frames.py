"""Hostile codec frames against an in-process server (issue 26): under a lossy delta codec
each chunk declares its codec, block size and record count, and each record is checked
before it is spooled. A frame that breaks any of these is refused with its own stable
reason and counted, and an honest upload afterwards still commits and folds."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from dvla.client.transfer import upload_messages
from dvla.common.chunkwire import ChunkMessage
from dvla.common.codec import StreamFormat, stream_digest
from dvla.common.delta_codecs import BlockCodec
from dvla.common.streams import codec_format
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import (
    Server,
    WireSite,
    base_config,
    initial,
    manifest,
    two_sites_in_round,
)

C = grpc.StatusCode
NUMEL = manifest().numel  # 8256: int8's 33 records of 260 bytes, 15 a chunk (3 chunks)
FAULT_MODEL = Path(__file__).parents[2] / "docs" / "explanation" / "fault-model.md"


def _cfg(codec: object) -> dict:  # type: ignore[type-arg]
    cfg = base_config()
    cfg["transfer"]["delta_codec"] = codec
    return cfg


def _delta() -> np.ndarray:
    return (np.random.default_rng(7).standard_normal(NUMEL) * 0.02).astype(np.float32)


def _records(codec: BlockCodec, x: np.ndarray) -> np.ndarray:
    rec = np.empty(codec.stream_bytes(x.size), np.uint8)
    codec.encode_padded(x, rec)
    return rec


def _coded_upload(
    site: WireSite,
    records: np.ndarray,
    codec: BlockCodec,
    fmt: StreamFormat | None = None,
    wire_dtype: str | None = None,
) -> list[Any]:
    """The messages of a delta upload of ``records`` as an honest site streams them."""
    fmt = fmt or codec_format(site.s.fed.exp.transfer, codec, NUMEL)
    raw = records.tobytes()
    return list(
        upload_messages(
            site_id=site.site_id,
            token=site.token,
            round=1,
            kind="delta",
            raw=memoryview(raw),
            sha256=stream_digest(raw, fmt.chunk_size),
            fmt=fmt,
            level=None,
            start_seq=0,
            num_samples=10,
            num_episodes=0,
            metrics={"train_loss": 1.0},
            threads=1,
            wire_dtype=wire_dtype,
            codec=codec,
        )
    )


def _chunks(msgs: list[Any]) -> list[ChunkMessage]:
    return [m for m in msgs if isinstance(m, ChunkMessage)]


def _refusal(fn: Callable[[], object]) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as err:
        fn()
    return err.value.code(), err.value.details() or ""


def _set_scale(rec: np.ndarray, codec: BlockCodec, i: int, value: float) -> None:
    at = i * codec.record_bytes
    rec[at : at + 4] = np.array([value], np.float32).view(np.uint8)


def _topk_offsets(rec: np.ndarray, codec: BlockCodec, i: int) -> np.ndarray:
    """Record ``i``'s offsets and values, as a writable uint16 view."""
    return rec[i * codec.record_bytes : (i + 1) * codec.record_bytes].view(np.uint16)


def _decl(**fields: object) -> Callable[[list[Any]], None]:
    """Tamper with what chunk 0 declares (its bytes stay the honest ones)."""

    def tamper(msgs: list[Any]) -> None:
        for k, v in fields.items():
            setattr(_chunks(msgs)[0], k, v)

    return tamper


# A record in the second chunk (records 15..29), so a chunk of honest records went first.
R = 20


def _nan_scale(rec: np.ndarray, c: BlockCodec) -> None:
    _set_scale(rec, c, R, float("nan"))


def _inf_scale(rec: np.ndarray, c: BlockCodec) -> None:
    _set_scale(rec, c, R, float("inf"))


def _negative_scale(rec: np.ndarray, c: BlockCodec) -> None:
    _set_scale(rec, c, R, -1.0)


def _huge_scale(rec: np.ndarray, c: BlockCodec) -> None:
    # Finite, but int8's code -128 times it / 127 decodes to -Inf.
    _set_scale(rec, c, R, float(np.finfo(np.float32).max))
    rec[R * c.record_bytes + 4] = 0x80


def _offset_past_block(rec: np.ndarray, c: BlockCodec) -> None:
    _topk_offsets(rec, c, 1)[40] = c.block  # k = 41: the last offset


def _repeated_offset(rec: np.ndarray, c: BlockCodec) -> None:
    r = _topk_offsets(rec, c, 1)
    r[1] = r[0]


def _descending_pair(rec: np.ndarray, c: BlockCodec) -> None:
    r = _topk_offsets(rec, c, 1)
    r[0], r[1] = r[1], r[0]


def _nan_value(rec: np.ndarray, c: BlockCodec) -> None:
    _topk_offsets(rec, c, 1)[41 + 3] = 0x7FC0  # the 4th value: a bf16 NaN


INT8 = "int8"
TOPK = {"name": "topk"}  # fraction 0.01, block 4096: k = 41, 3 records of 164 bytes
# (case, codec, tamper with the records, tamper with the messages, reason, message part)
CASES: list[tuple[str, object, Any, Any, str, str]] = [
    ("nan_scale", INT8, _nan_scale, None, "codec_scale", "record 20 has scale nan"),
    ("inf_scale", INT8, _inf_scale, None, "codec_scale", "record 20 has scale inf"),
    ("negative_scale", INT8, _negative_scale, None, "codec_scale", "record 20 has scale -1.0"),
    ("huge_scale", INT8, _huge_scale, None, "codec_scale", "record 20 has scale 3.40282"),
    ("offset_past_block", TOPK, _offset_past_block, None, "codec_index", "names offset 4096"),
    ("repeated_offset", TOPK, _repeated_offset, None, "codec_index", "record 1 repeats"),
    ("descending_pair", TOPK, _descending_pair, None, "codec_index", "out of order"),
    ("nan_topk_value", TOPK, _nan_value, None, "nonfinite", "record 1 holds a NaN or Inf value"),
    ("scales_short", INT8, None, _decl(codec_scales=14), "codec_count", "declares 14 scales"),
    ("scales_none", INT8, None, _decl(codec_scales=0), "codec_count", "hold 15 int8 records"),
    ("int4_under_int8", INT8, None, _decl(codec="int4"), "codec_mismatch", "'int4'"),
    ("no_codec_under_int8", INT8, None, _decl(codec=""), "codec_mismatch", "codec ''"),
    ("other_block", INT8, None, _decl(codec_block_size=128), "codec_block_size", "uses 256"),
]


@pytest.mark.parametrize(
    ("codec_cfg", "tamper_records", "tamper_msgs", "reason", "part"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_a_hostile_codec_frame_is_refused_with_its_reason(
    make_server: Callable[..., Server],
    codec_cfg: object,
    tamper_records: Any,
    tamper_msgs: Any,
    reason: str,
    part: str,
) -> None:
    s, a, b = two_sites_in_round(lambda: make_server(_cfg(codec_cfg)))
    codec = s.fed.exp.transfer.codec("delta")
    assert codec is not None
    before = s.fed.master.copy()  # type: ignore[union-attr]
    honest = _records(codec, _delta())
    bad = honest.copy()
    if tamper_records is not None:
        tamper_records(bad, codec)
    msgs = _coded_upload(a, bad, codec)
    if tamper_msgs is not None:
        tamper_msgs(msgs)
    code, msg = _refusal(lambda: a.upload(msgs))
    assert (code, s.rejected(reason)) == (C.INVALID_ARGUMENT, 1), msg
    assert part in msg and len(msg) < 400, msg
    assert "site-a" not in s.fed.uploaded(1)
    # Nothing was corrupted: honest uploads of both sites commit, and the round folds what
    # the codec decodes from them.
    assert a.upload(_coded_upload(a, honest, codec)).committed
    assert b.upload(_coded_upload(b, honest, codec)).committed
    assert a.wait(after=1).plan.round == 2
    decoded = codec.decode(honest, np.empty(codec.records(NUMEL) * codec.block, np.float32))
    np.testing.assert_allclose(s.fed.master, before + decoded[:NUMEL], rtol=0, atol=1e-6)


def test_a_bf16_experiment_refuses_a_chunk_that_declares_a_codec(
    make_server: Callable[..., Server],
) -> None:
    s, a, _ = two_sites_in_round(make_server)
    msgs = a.messages(a.delta_bits(0.01), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
    _decl(codec="int8", codec_block_size=256, codec_scales=15)(msgs)
    code, msg = _refusal(lambda: a.upload(msgs))
    assert (code, s.rejected("codec_mismatch")) == (C.INVALID_ARGUMENT, 1)
    assert "declares codec 'int8'" in msg and "delta stream is bfloat16, no codec" in msg
    assert a.upload_delta(1).committed


def test_an_initial_upload_under_a_codec_declares_none(
    make_server: Callable[..., Server],
) -> None:
    s = make_server(_cfg(INT8))
    a = WireSite(s, "site-a")
    a.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    msgs = a.messages(initial().tobytes(), round=0, kind=pb.PAYLOAD_KIND_INITIAL, itemsize=4)
    _decl(codec="int8", codec_block_size=256, codec_scales=15)(msgs)
    code, msg = _refusal(lambda: a.upload(msgs))
    assert (code, s.rejected("codec_mismatch")) == (C.INVALID_ARGUMENT, 1)
    assert "initial stream is float32, no codec" in msg, msg
    assert a.upload_initial().committed


def test_an_open_that_is_not_the_codecs_stream_is_refused(
    make_server: Callable[..., Server],
) -> None:
    s, a, b = two_sites_in_round(lambda: make_server(_cfg(INT8)))
    codec = s.fed.exp.transfer.codec("delta")
    assert codec is not None
    honest = _records(codec, _delta())
    # A site that sends bf16 where the experiment takes int8 records.
    code, msg = _refusal(lambda: a.upload_delta(1))
    assert (code, s.rejected("wire_dtype")) == (C.INVALID_ARGUMENT, 1)
    assert "travels as uint8, got bfloat16" in msg, msg
    # One record more than the scope's 33: the server would size a spool from it.
    fmt = codec_format(s.fed.exp.transfer, codec, NUMEL)
    longer = StreamFormat(fmt.compression, fmt.chunk_size, 1, fmt.total_raw_bytes + 260)
    extra = np.concatenate([honest, honest[:260]])
    code, msg = _refusal(lambda: a.upload(_coded_upload(a, extra, codec, fmt=longer)))
    assert (code, s.rejected("size_mismatch")) == (C.INVALID_ARGUMENT, 1)
    assert "upload of 8840 bytes; the scope is 8580 bytes as uint8" in msg, msg
    assert a.upload(_coded_upload(a, honest, codec)).committed
    assert b.upload(_coded_upload(b, honest, codec)).committed
    assert a.wait(after=1).plan.round == 2


def test_every_codec_refusal_reason_is_documented() -> None:
    table = FAULT_MODEL.read_text().split("## Refusal reasons")[1].split("\n## ")[0]
    for reason in {c[4] for c in CASES} | {"wire_dtype", "size_mismatch"}:
        assert f"`{reason}`" in table, reason
