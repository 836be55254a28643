"""The scope's byte streams, and the one place their format is built.

An experiment moves its scope in three streams, all cut in ``transfer.chunk_size_bytes``
chunks and compressed as ``transfer.compression`` says:

- ``initial``: the site's initial scope in float32, once, to seed the master exactly;
- ``broadcast``: the round's global, the bfloat16 image of the float32 master;
- ``delta``: a site's update, local - global taken in float32, sent as bfloat16.

Under a lossy codec (``transfer.delta_codec`` / ``transfer.broadcast_codec``: int8, int4,
nf4, topk) the delta or the broadcast is instead the codec's fixed-size records, bytes on
the wire (``uint8``), each chunk a whole number of records (common/delta_codecs.py).

The server (upload rules, the broadcast, the format it tells registrants) and the site
(its uploads, the download it resumes from its spool) each need these formats; they take
them from ``scope_format`` so that the two ends cannot drift apart. Nothing here knows
protobuf: ``common/wire.py`` maps the dtype names to the wire's enums.
"""

from __future__ import annotations

from typing import Literal, Protocol

from dvla.common.codec import Compression, StreamError, StreamFormat
from dvla.common.delta_codecs import BlockCodec
from dvla.common.peer_text import clip
from dvla.common.tensors import Manifest

StreamKind = Literal["initial", "broadcast", "delta"]
WireDType = Literal["float32", "bfloat16", "float16", "uint8"]

# The wire dtype of each stream of the scope.
WIRE_DTYPES: dict[StreamKind, WireDType] = {
    "initial": "float32",
    "broadcast": "bfloat16",
    "delta": "bfloat16",
}
_ITEMSIZE: dict[str, int] = {"float32": 4, "bfloat16": 2, "float16": 2, "uint8": 1}


class StreamSettings(Protocol):
    """What a stream format takes from the experiment (``TransferConfig`` is one)."""

    @property
    def compression(self) -> Compression: ...

    @property
    def chunk_size_bytes(self) -> int: ...


def wire_itemsize(wire_dtype: str) -> int:
    """Bytes per element of a wire dtype (ValueError for one the wire does not carry)."""
    try:
        return _ITEMSIZE[wire_dtype]
    except KeyError:
        raise ValueError(f"wire dtype {wire_dtype!r}; valid: {sorted(_ITEMSIZE)}") from None


def stream_codec(transfer: StreamSettings, kind: StreamKind) -> BlockCodec | None:
    """The lossy codec of the ``kind`` stream (None: the kind's lossless wire dtype)."""
    codec = getattr(transfer, "codec", None)  # TransferConfig has it; a bare stand-in not
    if kind == "initial" or codec is None:
        return None
    got: BlockCodec | None = codec(kind)
    return got


def wire_dtype_of(transfer: StreamSettings, kind: StreamKind) -> WireDType:
    """The wire dtype the ``kind`` stream's header declares."""
    return "uint8" if stream_codec(transfer, kind) is not None else WIRE_DTYPES[kind]


def scope_format(transfer: StreamSettings, manifest: Manifest, kind: StreamKind) -> StreamFormat:
    """The format of the ``kind`` stream of a scope of ``manifest``'s shape."""
    if kind not in WIRE_DTYPES:
        raise ValueError(f"stream kind {kind!r}; valid: {sorted(WIRE_DTYPES)}")
    codec = stream_codec(transfer, kind)
    if codec is not None:
        return codec_format(transfer, codec, manifest.numel)
    itemsize = wire_itemsize(WIRE_DTYPES[kind])
    return StreamFormat(
        transfer.compression, transfer.chunk_size_bytes, itemsize, manifest.numel * itemsize
    )


def codec_format(transfer: StreamSettings, codec: BlockCodec, numel: int) -> StreamFormat:
    """A codec stream: whole records per chunk (as many as ``chunk_size_bytes`` holds),
    zstd over them (records have no byte planes to shuffle)."""
    compression: Compression = "none" if transfer.compression == "none" else "zstd"
    per = codec.records_per_chunk(transfer.chunk_size_bytes)
    return StreamFormat(compression, per * codec.record_bytes, 1, codec.stream_bytes(numel))


def check_codec_name(
    codec: BlockCodec | None, decl: tuple[str, int, int], kind: StreamKind = "delta"
) -> None:
    """The codec and block size a chunk declares (``decl``: name, block size, scale
    count, as common/chunkwire.CodecDecl) are the experiment's for the ``kind`` stream:
    checked before anything of the chunk is read, by the server for an upload and by
    the site for the broadcast (StreamError)."""
    name, block, _ = decl
    want = codec.name if codec is not None else ""
    if name != want:
        raise StreamError(
            "codec_mismatch",
            f"chunk declares codec {clip(name)!r}; this experiment's {kind} stream is "
            + (f"{want} (transfer.{kind}_codec)" if want else f"{WIRE_DTYPES[kind]}, no codec"),
        )
    if codec is not None and block != codec.block:
        raise StreamError(
            "codec_block_size",
            f"chunk declares block size {block}; this experiment's {codec.name} codec uses "
            f"{codec.block}",
        )


def check_codec_count(codec: BlockCodec, seq: int, length: int, scales: int) -> None:
    """The scale count a chunk declares is the number of records its span holds."""
    want = length // codec.record_bytes
    if scales != want or length % codec.record_bytes:
        raise StreamError(
            "codec_count",
            f"chunk {seq} declares {scales} scales; its {length} bytes hold {want} "
            f"{codec.name} records of {codec.record_bytes} bytes",
        )
