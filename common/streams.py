"""The scope's byte streams, and the one place their format is built.

An experiment moves its scope in three streams, all cut in ``transfer.chunk_size_bytes``
chunks and compressed as ``transfer.compression`` says:

- ``initial``: the site's initial scope in float32, once, to seed the master exactly;
- ``broadcast``: the round's global, the bfloat16 image of the float32 master;
- ``delta``: a site's update, local - global taken in float32, sent as bfloat16.

The server (upload rules, the broadcast, the format it tells registrants) and the site
(its uploads, the download it resumes from its spool) each need these formats; they take
them from ``scope_format`` so that the two ends cannot drift apart. Nothing here knows
protobuf: ``common/wire.py`` maps the dtype names to the wire's enums.
"""

from __future__ import annotations

from typing import Literal, Protocol

from dvla.common.codec import Compression, StreamFormat
from dvla.common.tensors import Manifest

StreamKind = Literal["initial", "broadcast", "delta"]
WireDType = Literal["float32", "bfloat16", "float16"]

# The wire dtype of each stream of the scope.
WIRE_DTYPES: dict[StreamKind, WireDType] = {
    "initial": "float32",
    "broadcast": "bfloat16",
    "delta": "bfloat16",
}
_ITEMSIZE: dict[str, int] = {"float32": 4, "bfloat16": 2, "float16": 2}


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


def scope_format(transfer: StreamSettings, manifest: Manifest, kind: StreamKind) -> StreamFormat:
    """The format of the ``kind`` stream of a scope of ``manifest``'s shape."""
    if kind not in WIRE_DTYPES:
        raise ValueError(f"stream kind {kind!r}; valid: {sorted(WIRE_DTYPES)}")
    itemsize = wire_itemsize(WIRE_DTYPES[kind])
    return StreamFormat(
        transfer.compression, transfer.chunk_size_bytes, itemsize, manifest.numel * itemsize
    )
