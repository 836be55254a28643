"""Lossy delta codecs: block-wise absmax quantization (int8, int4, NF4) and top-k.

A lossy codec cuts the scope's flat float32 stream (the tensors in manifest order) into
blocks of ``block`` elements, the last one padded with zeros, and codes each block as one
**record** of a fixed size:

- ``int8``: float32 absmax, then ``block`` int8 values ``round(127 x / absmax)``
  (1 + 4/block bytes per element);
- ``int4``: float32 absmax, then ``block`` 4-bit values ``round(7 x / absmax) + 8``
  (0.5 + 4/block);
- ``nf4``: float32 absmax, then ``block`` 4-bit indices into QLoRA's NF4 code book
  (0.5 + 4/block);
- ``topk``: ``k`` uint16 offsets in the block, ascending, then their ``k`` bfloat16
  values (4k/block).

The absmax codecs are bitsandbytes' and NVFlare's block-wise quantization (one scale per
block); ``topk`` keeps the ``k = ceil(fraction x block)`` largest magnitudes of each block.
Fixed-size records let a receiver size and check everything from the experiment alone:
a chunk of the stream holds whole records, declares how many, and each record is checked
(its scale finite and non-negative, its offsets in range and strictly ascending, its
values finite: whatever passes decodes to finite float32) before it is spooled
(``CodecError`` with a stable reason). A block never spans the server's 64 Ki-element
fold block (``block`` is a power of two), so the fold decodes each spooled update one fold
block at a time into a shared buffer: there is no float32 copy of any site's update.

Error feedback (Seide et al., 2014; Karimireddy et al., 2019) is the site's
(``client/residual.py``): it codes ``delta + residual`` and keeps what the code lost as
the next round's residual. ``decode`` is the one function both ends use, so the residual
a site keeps is exactly what the server did not get.

A codec is a plugin (``dvla.codecs``, common/plugins.py); these are decent-vla's own.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvla.common.tensors import bf16_bits_to_f32, bf16_has_nonfinite, f32_to_bf16_bits

# A codec block may not span the server's fold block (server/aggregate.py BLOCK_ELEMS).
FOLD_BLOCK_ELEMS = 1 << 16
MIN_BLOCK, MAX_QUANT_BLOCK = 64, 4096
MAX_TOPK_BLOCK = FOLD_BLOCK_ELEMS  # offsets are uint16

# QLoRA's NF4 code book (Dettmers et al., 2023, appendix E), as bitsandbytes has it.
NF4_CODE = np.array(
    [
        -1.0,
        -0.6961928009986877,
        -0.5250730514526367,
        -0.39491748809814453,
        -0.28444138169288635,
        -0.18477343022823334,
        -0.09105003625154495,
        0.0,
        0.07958029955625534,
        0.16093020141124725,
        0.24611230194568634,
        0.33791524171829224,
        0.44070982933044434,
        0.5626170039176941,
        0.7229568362236023,
        1.0,
    ],
    dtype=np.float32,
)
_NF4_MIDPOINTS = (NF4_CODE[1:] + NF4_CODE[:-1]) / 2


class CodecError(ValueError):
    """A codec stream or record that breaks the codec's contract; ``reason`` is stable."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def check_block_size(block: int, largest: int) -> None:
    if not (MIN_BLOCK <= block <= largest and block & (block - 1) == 0):
        raise ValueError(f"block size {block}; valid: a power of two from {MIN_BLOCK} to {largest}")


@dataclass(frozen=True)
class BlockCodec:
    """A lossy codec of fixed-size records, one per block of ``block`` elements."""

    name: str
    block: int
    error_feedback: bool

    @property
    def record_bytes(self) -> int:
        raise NotImplementedError

    @property
    def lossless(self) -> bool:
        return False

    def records(self, numel: int) -> int:
        """Records of a scope of ``numel`` elements (an empty scope is one record)."""
        return max(1, -(-numel // self.block))

    def stream_bytes(self, numel: int) -> int:
        return self.records(numel) * self.record_bytes

    def records_per_chunk(self, chunk_size_bytes: int) -> int:
        return max(1, chunk_size_bytes // self.record_bytes)

    def describe(self) -> str:
        return f"{self.name}, block {self.block}" + (
            ", error feedback" if self.error_feedback else ""
        )

    def encode(self, x: np.ndarray, out: np.ndarray) -> None:
        """Code ``x`` (float32, a whole number of blocks) into ``out`` (uint8, as many
        records)."""
        raise NotImplementedError

    def decode(self, records: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Decode ``records`` (uint8, whole records) into ``out`` (float32, as many blocks)."""
        raise NotImplementedError

    def check(self, records: np.ndarray, first: int = 0) -> None:
        """Refuse records a decoder must not take (CodecError); ``first``: the index of
        the first record in the stream, for the message."""
        raise NotImplementedError

    def encode_padded(self, x: np.ndarray, out: np.ndarray) -> None:
        """``encode`` of ``x`` of any length: the last block is padded with zeros."""
        full = x.size // self.block * self.block
        n_rec = out.size // self.record_bytes
        if full:
            self.encode(x[:full], out[: full // self.block * self.record_bytes])
        if full < x.size or full // self.block < n_rec:
            tail = np.zeros(self.block, dtype=np.float32)
            tail[: x.size - full] = x[full:]
            self.encode(tail, out[full // self.block * self.record_bytes :])

    def chunk_span(self, seq: int, chunk_size: int, numel: int) -> tuple[int, int, int]:
        """(records, first element, end element) of chunk ``seq`` of a codec stream cut in
        ``chunk_size`` bytes (whole records) over ``numel`` elements; the end leaves out
        the last block's padding."""
        per = chunk_size // self.record_bytes
        n_rec = min(per, self.records(numel) - seq * per)
        start = seq * per * self.block
        return n_rec, start, min(numel, start + n_rec * self.block)

    def decode_into(self, records: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> np.ndarray:
        """Decode ``records`` and keep the first ``out.size`` elements in ``out``: whole
        blocks straight into it, a padded last block through ``scratch`` (``block``
        float32 elements)."""
        full = out.size // self.block
        if full:
            self.decode(records[: full * self.record_bytes], out[: full * self.block])
        if full * self.block < out.size:
            tail = records[full * self.record_bytes : (full + 1) * self.record_bytes]
            self.decode(tail, scratch[: self.block])
            out[full * self.block :] = scratch[: out.size - full * self.block]
        return out


_F32_MAX = np.finfo(np.float32).max


@functools.cache
def _max_scale(bits: int) -> np.float32:
    """The largest absmax whose most negative code (int8's -128, int4's -8: the encoder
    never writes them, a peer may) still decodes, as ``AbsmaxCodec.decode`` computes it,
    to a finite float32: a finite scale near float32's top otherwise decodes to -Inf."""
    top = np.float32((1 << (bits - 1)) - 1)
    step, worst = np.float32(1 / int(top)), -(top + np.float32(1))
    s = np.float32(_F32_MAX / -worst * top)
    with np.errstate(over="ignore"):
        while not np.isfinite(worst * (s * step)):  # the ulp the division rounded up
            s = np.nextafter(s, np.float32(0))
    return s


def _has_unwritten_code(body: np.ndarray, bits: int) -> np.ndarray:
    """Per record (rows of ``body``, its codes): whether it holds int8's -128 or int4's
    -8, the code ``AbsmaxCodec.encode`` clips away."""
    hit = body == 0x80 if bits == 8 else ((body & 0x0F) == 0) | ((body >> 4) == 0)
    out: np.ndarray = hit.any(axis=1)
    return out


def _scales(rec: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rec[:, :4]).view(np.float32).reshape(-1)


@dataclass(frozen=True)
class AbsmaxCodec(BlockCodec):
    """int8 / int4 / NF4: one float32 absmax per block, then the block's codes."""

    bits: int = 8
    nf4: bool = False

    @property
    def record_bytes(self) -> int:
        return 4 + self.block * self.bits // 8

    def encode(self, x: np.ndarray, out: np.ndarray) -> None:
        m = x.size // self.block
        xb = x.reshape(m, self.block)
        rec = out.reshape(m, self.record_bytes)
        absmax = np.max(np.abs(xb), axis=1) if m else np.zeros(0, np.float32)
        rec[:, :4] = absmax.astype(np.float32).view(np.uint8).reshape(m, 4)
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            if self.nf4:
                inv = np.where(absmax > 0, np.float32(1) / absmax, np.float32(0))
                y = xb * inv[:, None].astype(np.float32)
                codes = np.searchsorted(_NF4_MIDPOINTS, y).astype(np.uint8)
            else:
                top = np.float32((1 << (self.bits - 1)) - 1)  # 127, 7
                inv = np.where(absmax > 0, top / absmax, np.float32(0)).astype(np.float32)
                q = np.rint(xb * inv[:, None])
                np.clip(q, -top, top, out=q)
                codes = q.astype(np.int8)
                if self.bits == 4:
                    codes = (codes + 8).astype(np.uint8)
        if self.bits == 8:
            rec[:, 4:] = codes.view(np.uint8)
        else:
            c = codes.view(np.uint8)
            rec[:, 4:] = c[:, 0::2] | (c[:, 1::2] << 4)

    def decode(self, records: np.ndarray, out: np.ndarray) -> np.ndarray:
        rec = records.reshape(-1, self.record_bytes)
        m = rec.shape[0]
        ob = out.reshape(m, self.block)
        absmax = _scales(rec)
        body = rec[:, 4:]
        if self.bits == 8:
            np.multiply(
                body.view(np.int8),
                (absmax * np.float32(1 / 127))[:, None],
                out=ob,
                casting="unsafe",
            )
            return out
        lo, hi = body & 0x0F, body >> 4
        if self.nf4:
            ob[:, 0::2] = NF4_CODE[lo]
            ob[:, 1::2] = NF4_CODE[hi]
            ob *= absmax[:, None]
        else:
            ob[:, 0::2] = lo
            ob[:, 1::2] = hi
            ob -= np.float32(8)
            ob *= (absmax * np.float32(1 / 7))[:, None]
        return out

    def check(self, records: np.ndarray, first: int = 0) -> None:
        rec = records.reshape(-1, self.record_bytes)
        s = _scales(rec)
        bad = ~(np.isfinite(s) & (s >= 0))
        if not self.nf4:  # NF4's codes lie in [-1, 1]: any finite scale decodes finite
            over = np.flatnonzero(s > _max_scale(self.bits))  # NaN compares False
            if over.size:
                bad[over[_has_unwritten_code(rec[over, 4:], self.bits)]] = True
        if bad.any():
            i = int(np.argmax(bad))
            why = "a scale must be finite and non-negative"
            if np.isfinite(s[i]) and s[i] >= 0:
                why = (
                    f"above {float(_max_scale(self.bits)):.7g} a record may not hold the code "
                    f"{-(1 << (self.bits - 1))}, which no encoder writes and which decodes "
                    "past float32's range"
                )
            raise CodecError("codec_scale", f"record {first + i} has scale {float(s[i])!r}; {why}")


@dataclass(frozen=True)
class TopKCodec(BlockCodec):
    """The ``k`` largest magnitudes of each block: uint16 offsets, then bfloat16 values."""

    fraction: float = 0.01

    @property
    def k(self) -> int:
        return max(1, min(self.block, math.ceil(self.fraction * self.block - 1e-9)))

    @property
    def record_bytes(self) -> int:
        return 4 * self.k

    def describe(self) -> str:
        return f"topk {self.fraction:g}, block {self.block}" + (
            ", error feedback" if self.error_feedback else ""
        )

    def encode(self, x: np.ndarray, out: np.ndarray) -> None:
        m, k = x.size // self.block, self.k
        xb = x.reshape(m, self.block)
        rec = out.reshape(m, self.record_bytes).view(np.uint16)
        mag = np.abs(xb)
        if k < self.block:
            idx = np.argpartition(mag, self.block - k, axis=1)[:, self.block - k :]
        else:
            idx = np.broadcast_to(np.arange(self.block), (m, self.block))
        idx = np.sort(idx, axis=1)
        rec[:, :k] = idx
        rec[:, k:] = f32_to_bf16_bits(np.take_along_axis(xb, idx, axis=1))

    def decode(self, records: np.ndarray, out: np.ndarray) -> np.ndarray:
        k = self.k
        rec = records.reshape(-1, self.record_bytes).view(np.uint16)
        ob = out.reshape(rec.shape[0], self.block)
        ob[...] = 0
        vals = bf16_bits_to_f32(np.ascontiguousarray(rec[:, k:]))
        np.put_along_axis(ob, rec[:, :k].astype(np.intp), vals, axis=1)
        return out

    def check(self, records: np.ndarray, first: int = 0) -> None:
        k = self.k
        rec = records.reshape(-1, self.record_bytes).view(np.uint16)
        idx = rec[:, :k]
        over = idx >= self.block
        if over.any():
            i = int(np.argmax(over.any(axis=1)))
            raise CodecError(
                "codec_index",
                f"record {first + i} names offset {int(idx[i].max())}; offsets lie in "
                f"[0, {self.block})",
            )
        if k > 1:
            order = np.diff(idx.astype(np.int32), axis=1) <= 0
            if order.any():
                i = int(np.argmax(order.any(axis=1)))
                raise CodecError(
                    "codec_index",
                    f"record {first + i} repeats an offset or lists them out of order; "
                    "a record's offsets are strictly ascending",
                )
        if bf16_has_nonfinite(rec[:, k:]):
            i = int(np.argmax(((rec[:, k:] & 0x7F80) == 0x7F80).any(axis=1)))  # exponent all ones
            raise CodecError(
                "nonfinite",
                f"record {first + i} holds a NaN or Inf value; an update must be finite",
            )


def build(config: Any) -> BlockCodec:
    """The codec an experiment's ``transfer.delta_codec`` / ``broadcast_codec`` names
    (one of decent-vla's own lossy codecs)."""
    name = config.name
    ef = bool(getattr(config, "error_feedback", False))
    if name == "int8":
        return AbsmaxCodec(name, config.block_size, ef, bits=8)
    if name == "int4":
        return AbsmaxCodec(name, config.block_size, ef, bits=4)
    if name == "nf4":
        return AbsmaxCodec(name, config.block_size, ef, bits=4, nf4=True)
    if name == "topk":
        return TopKCodec(name, config.block_size, ef, fraction=config.fraction)
    raise ValueError(f"codec {name!r}; decent-vla's own lossy codecs: int8, int4, nf4, topk")
