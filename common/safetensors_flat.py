"""safetensors files of float32 buffers, written and read without a full copy.

safetensors' own numpy writer serialises every tensor to ``bytes`` first, which doubles
peak memory for a multi-GB master. The format is simple and public (8-byte little-endian
header length, a JSON header with dtype/shape/data_offsets, then the raw data), so the
server streams its buffers straight to disk. Files are ordinary safetensors: torch and
``safetensors.safe_open`` read them.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dvla.common.direct_io import ALIGN, DirectWriter, aligned_empty
from dvla.common.peer_text import echo
from dvla.common.tensors import Manifest

_MAX_HEADER_BYTES = 100 * 1024 * 1024


def write_arrays(
    path: Path, items: Sequence[tuple[str, np.ndarray]], metadata: dict[str, str] | None = None
) -> None:
    """Write float32 arrays as one safetensors file, with O_DIRECT where the disk has it,
    and fsync it."""
    hdr: dict[str, object] = {}
    pos = 0
    for name, a in items:
        if a.dtype != np.float32 or not a.flags.c_contiguous:
            raise ValueError(f"{name}: expected a contiguous float32 array, got {a.dtype}")
        hdr[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [pos, pos + a.nbytes]}
        pos += a.nbytes
    if metadata:
        hdr["__metadata__"] = metadata
    raw = json.dumps(hdr, separators=(",", ":")).encode()
    # Pad the header (safetensors allows trailing spaces) so the data starts on a page:
    # O_DIRECT then writes page-aligned buffers (the master) without a copy.
    raw += b" " * (-(8 + len(raw)) % ALIGN)
    with DirectWriter(path) as f:
        f.write(struct.pack("<Q", len(raw)) + raw)
        for _, a in items:
            f.write(memoryview(a.reshape(-1)).cast("B"))


_ITEMSIZE = {"F32": 4, "BF16": 2, "F16": 2}


def _read_header(f) -> tuple[dict, int]:  # type: ignore[no-untyped-def]
    """The tensor entries of a safetensors file and where its data starts, every entry
    checked against the file's size: a torn or foreign file is a ValueError, and nothing
    read back is sized from a claim the file cannot back."""
    size = os.fstat(f.fileno()).st_size
    head = f.read(8)
    if len(head) != 8:
        raise ValueError("not a safetensors file (shorter than its header length)")
    (n,) = struct.unpack("<Q", head)
    if n > min(_MAX_HEADER_BYTES, size - 8):
        raise ValueError(f"safetensors header of {n} bytes is not plausible")
    hdr = json.loads(f.read(n))
    if not isinstance(hdr, dict):
        raise ValueError("safetensors header is not a JSON object")
    hdr.pop("__metadata__", None)
    for name, e in hdr.items():
        _check_entry(name, e, size - 8 - n)
    return hdr, 8 + n


def _check_entry(name: str, e: object, data_bytes: int) -> None:
    if not isinstance(e, dict) or e.get("dtype") not in _ITEMSIZE:
        raise ValueError(f"tensor {echo(name)}: not a float tensor entry")
    shape, offsets = e.get("shape"), e.get("data_offsets")
    if not (
        isinstance(shape, list)
        and all(type(d) is int and d >= 0 for d in shape)
        and isinstance(offsets, list)
        and len(offsets) == 2
        and all(type(o) is int for o in offsets)
        and 0 <= offsets[0] <= offsets[1] <= data_bytes
        and offsets[1] - offsets[0] == math.prod(shape) * _ITEMSIZE[e["dtype"]]
    ):
        raise ValueError(f"tensor {echo(name)}: shape and offsets do not fit the file")


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every float32 tensor of a safetensors file, as numpy arrays."""
    out = {}
    with open(path, "rb") as f:
        hdr, base = _read_header(f)
        for name, e in hdr.items():
            if e["dtype"] != "F32":
                raise ValueError(f"{path}: tensor {name!r} is {e['dtype']}, expected F32")
            a = aligned_empty(tuple(e["shape"]), np.float32)
            f.seek(base + e["data_offsets"][0])
            if f.readinto(memoryview(a.reshape(-1)).cast("B")) != a.nbytes:
                raise ValueError(f"{path}: tensor {name!r} is truncated")
            out[name] = a
    return out


def write_flat(
    path: Path, manifest: Manifest, flat: np.ndarray, metadata: dict[str, str] | None = None
) -> None:
    """Write ``flat`` (float32, manifest order) with one named tensor per manifest entry."""
    if flat.dtype != np.float32 or flat.size != manifest.numel:
        raise ValueError(
            f"flat buffer is {flat.dtype} x {flat.size}, manifest needs float32 x {manifest.numel}"
        )
    items = [(s.name, flat[a:b].reshape(s.shape)) for s, a, b in manifest.offsets()]
    write_arrays(path, items, metadata)


def read_flat(path: Path, manifest: Manifest) -> np.ndarray:
    """Read a file written by write_flat into one float32 buffer (checks the layout)."""
    with open(path, "rb") as f:
        hdr, base = _read_header(f)  # checked against the file: the manifest may not be
        flat = aligned_empty(manifest.numel, np.float32)
        if set(hdr) != {s.name for s in manifest.tensors}:
            missing = sorted({s.name for s in manifest.tensors} - set(hdr))
            raise ValueError(
                f"{path}: tensors differ from the manifest "
                f"(missing {missing[:3]}, file has {len(hdr)} tensors)"
            )
        for spec, start, stop in manifest.offsets():
            e = hdr[spec.name]
            if e["dtype"] != "F32" or e["shape"] != list(spec.shape):
                raise ValueError(
                    f"{path}: tensor {spec.name!r} is {e['dtype']} "
                    f"{e['shape']}, manifest says F32 {list(spec.shape)}"
                )
            f.seek(base + e["data_offsets"][0])
            view = memoryview(flat[start:stop]).cast("B")
            if f.readinto(view) != len(view):
                raise ValueError(f"{path}: tensor {spec.name!r} is truncated")
    return flat
