"""The scope's stream formats come from one constructor, the same at the server and site."""

from __future__ import annotations

import pytest

from dvla.common.codec import StreamFormat
from dvla.common.config import TransferConfig
from dvla.common.streams import WIRE_DTYPES, scope_format, wire_itemsize
from dvla.common.tensors import Manifest, TensorSpec

MANIFEST = Manifest.of([TensorSpec("a", (3, 5), "float32"), TensorSpec("b", (7,), "bfloat16")])
TRANSFER = TransferConfig(chunk_size_bytes=8192, compression="zstd")


@pytest.mark.parametrize(("kind", "itemsize"), [("initial", 4), ("broadcast", 2), ("delta", 2)])
def test_each_stream_has_its_wire_dtype(kind, itemsize) -> None:  # type: ignore[no-untyped-def]
    fmt = scope_format(TRANSFER, MANIFEST, kind)
    assert fmt == StreamFormat("zstd", 8192, itemsize, 22 * itemsize)
    assert wire_itemsize(WIRE_DTYPES[kind]) == itemsize


def test_unknown_kinds_and_dtypes_are_refused_with_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="valid: \\['broadcast', 'delta', 'initial'\\]"):
        scope_format(TRANSFER, MANIFEST, "global")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="bfloat16"):
        wire_itemsize("int8")
