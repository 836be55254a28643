"""Tensor layout of a federated scope, and bfloat16 <-> float32 in plain numpy.

A scope is an ordered manifest of tensors. On the wire and in every spool file the scope is
one flat stream: the tensors concatenated in manifest order, each in the stream's element
type. numpy has no bfloat16, so bfloat16 travels as uint16 bit patterns: bf16 -> fp32 is a
16-bit shift, fp32 -> bf16 rounds to nearest even (as torch does).
"""

from __future__ import annotations

import hashlib
import math
import sys
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import structlog

from dvla.common.peer_text import echo

DTYPE_ITEMSIZE = {"float32": 4, "bfloat16": 2, "float16": 2}


@dataclass(frozen=True, slots=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str  # dtype at the site: float32 | bfloat16 | float16

    @property
    def numel(self) -> int:
        return math.prod(self.shape)


# Bounds on any manifest, checked before anything is sized from one. The largest scope of
# the paper is pi0.5 in full, 3.35 B elements in about 800 tensors.
MAX_TENSORS = 200_000
MAX_NAME_LENGTH = 512
MAX_RANK = 8
MAX_NUMEL = 1 << 36  # 68.7 G elements: 20x the paper's largest scope, 275 GB as float32


def _check_name(name: str) -> None:
    if not 0 < len(name) <= MAX_NAME_LENGTH or not name.isprintable():
        raise ValueError(
            f"tensor name {echo(name)} is not valid: 1-{MAX_NAME_LENGTH} printable characters"
        )


def _checked_numel(s: TensorSpec) -> int:
    if len(s.shape) > MAX_RANK:
        raise ValueError(f"tensor {echo(s.name)} has rank {len(s.shape)}; at most {MAX_RANK}")
    n = 1
    for d in s.shape:
        if not 0 <= d <= MAX_NUMEL:
            raise ValueError(f"tensor {echo(s.name)} has dimension {d}; valid: 0..{MAX_NUMEL}")
        n *= d
        if n > MAX_NUMEL:
            raise ValueError(f"tensor {echo(s.name)} holds more than {MAX_NUMEL} elements")
    return n


class ManifestMismatch(ValueError):
    """Two manifests differ; the message names the first differing tensor."""


@dataclass(frozen=True)
class Manifest:
    tensors: tuple[TensorSpec, ...]

    @classmethod
    def of(cls, specs: Iterable[TensorSpec]) -> Manifest:
        """A checked manifest: linear in its size and bounded in tensor count, name length,
        rank and total elements, so a manifest from a peer costs nothing to refuse."""
        out: list[TensorSpec] = []
        seen: set[str] = set()
        total = 0
        for s in specs:
            if len(out) >= MAX_TENSORS:
                raise ValueError(f"manifest lists more than {MAX_TENSORS} tensors")
            _check_name(s.name)
            if s.name in seen:
                raise ValueError(f"manifest lists tensor {echo(s.name)} twice")
            seen.add(s.name)
            if s.dtype not in DTYPE_ITEMSIZE:
                raise ValueError(
                    f"tensor {echo(s.name)} has dtype {echo(s.dtype)}; "
                    f"valid: {sorted(DTYPE_ITEMSIZE)}"
                )
            total += _checked_numel(s)
            if total > MAX_NUMEL:
                raise ValueError(
                    f"manifest holds more than {MAX_NUMEL} elements (at tensor {echo(s.name)})"
                )
            out.append(s)
        return cls(tuple(out))

    def __len__(self) -> int:
        return len(self.tensors)

    @property
    def numel(self) -> int:
        return sum(s.numel for s in self.tensors)

    def offsets(self) -> list[tuple[TensorSpec, int, int]]:
        """(spec, start, stop) in elements of the flat stream."""
        out, pos = [], 0
        for s in self.tensors:
            out.append((s, pos, pos + s.numel))
            pos += s.numel
        return out

    def digest(self) -> str:
        h = hashlib.sha256()
        for s in self.tensors:
            h.update(f"{s.name}|{','.join(map(str, s.shape))}|{s.dtype}\n".encode())
        return h.hexdigest()

    def check_same(self, other: Manifest, *, ours: str = "round", theirs: str = "site") -> None:
        """Raise ManifestMismatch naming the first tensor where ``other`` differs."""
        for i, (a, b) in enumerate(zip(self.tensors, other.tensors, strict=False)):
            if a != b:
                raise ManifestMismatch(
                    f"tensor #{i} differs: {ours} has {echo(a.name)} shape {list(a.shape)} "
                    f"{a.dtype}, {theirs} has {echo(b.name)} shape {list(b.shape)} {b.dtype}"
                )
        if len(self.tensors) != len(other.tensors):
            longer, who = (
                (self, ours) if len(self.tensors) > len(other.tensors) else (other, theirs)
            )
            first = longer.tensors[min(len(self.tensors), len(other.tensors))]
            raise ManifestMismatch(
                f"{ours} has {len(self.tensors)} tensors, {theirs} has {len(other.tensors)}; "
                f"first extra tensor ({who}): {echo(first.name)}"
            )


# ------------------------------------------------------------------------- bf16 in numpy
# Elements per block of the casts: the temporaries stay in L2 (64 Ki: 1.7x faster than
# 4 Mi blocks for f32 -> bf16 here) and are reused.
_BLOCK = 1 << 16
# From this many elements on, the bulk path runs common/bf16_kernels.py's fused loops
# (numba) instead of the numpy passes here; below it numba is never imported.
FAST_MIN = 1 << 16


_unavailable: str | None = None  # why the kernels could not load, once they could not


def fast_kernels(size: int) -> ModuleType | None:
    """common/bf16_kernels.py where ``size`` elements are worth its kernels, else None.

    Where numba cannot load (a numpy it does not support yet, a platform LLVM lacks), the
    numpy forms run instead, the same bytes more slowly, and one warning says why."""
    global _unavailable
    if size < FAST_MIN or _unavailable is not None:
        return None
    try:
        from dvla.common import bf16_kernels
    except Exception as err:  # ImportError, or numba's own errors while it compiles
        _unavailable = f"{type(err).__name__}: {err}"
        structlog.get_logger("dvla.kernels").warning(
            "kernels.unavailable", error=_unavailable, fallback="numpy"
        )
        return None
    return bf16_kernels


_preloading: threading.Thread | None = None


def preload_fast_kernels(size: int) -> None:
    """Load the kernels on a thread of their own where ``size`` elements will use them, so
    a round does not wait for numba to load (0.7 s here, 1.7 s on a machine's first run,
    when it compiles): the first round of a 100 M federation took 1.7 s longer than the
    next without. Not a daemon thread: an import cut off at exit could fail loudly."""
    global _preloading
    if size < FAST_MIN or _preloading is not None or "dvla.common.bf16_kernels" in sys.modules:
        return
    _preloading = threading.Thread(
        target=fast_kernels, args=(size,), name="dvla-kernels-load", daemon=False
    )
    _preloading.start()


def fast_kernels_loaded() -> None:
    """Wait for preload_fast_kernels' thread, if one runs."""
    if _preloading is not None:
        _preloading.join()


def _bf16_block(u: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> None:
    r = tmp[: u.size]
    np.right_shift(u, 16, out=r)
    r &= 1
    r += 0x7FFF
    r += u
    np.right_shift(r, 16, out=out, casting="unsafe")  # the narrowing cast in the same pass
    # Rounding can carry a NaN's mantissa into an Inf pattern, or past the sign bit into
    # a zero (0x7FFFFFFF rounds to 0x8000), so NaNs are found in the source.
    if int(np.max(u & 0x7FFFFFFF, initial=0)) > 0x7F800000:
        idx = np.flatnonzero((u & 0x7FFFFFFF) > 0x7F800000)
        out[idx] = ((u[idx] >> 16) | 0x0040).astype(np.uint16)


def f32_to_bf16_bits(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Round float32 to bfloat16 (nearest even) and return the uint16 bit patterns.

    Works block by block (into ``out`` when given, for a buffer reused every round).
    """
    u = np.ascontiguousarray(x, dtype=np.float32).reshape(-1).view(np.uint32)
    if out is None:
        out = np.empty(u.size, dtype=np.uint16)
    flat_out = out.reshape(-1)
    k = fast_kernels(u.size)
    if k is not None and flat_out.flags.c_contiguous:
        k.f32_bits_to_bf16(u, flat_out)
        return out.reshape(np.shape(x))
    tmp = np.empty(min(_BLOCK, u.size), dtype=np.uint32)
    for a in range(0, u.size, _BLOCK):
        _bf16_block(u[a : a + _BLOCK], flat_out[a : a + _BLOCK], tmp)
    return out.reshape(np.shape(x))


def bf16_bits_to_f32(b: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    b = np.asarray(b, dtype=np.uint16)
    if out is None:
        out = np.empty(b.shape, dtype=np.float32)
    o = out.reshape(-1).view(np.uint32)
    flat = b.reshape(-1)
    for a in range(0, flat.size, _BLOCK):
        blk = o[a : a + _BLOCK]
        blk[...] = flat[a : a + _BLOCK]
        blk <<= 16
    return out


def bf16_has_nonfinite(b: np.ndarray) -> bool:
    """True where any bfloat16 pattern is NaN or +-Inf (exponent bits all ones)."""
    b = np.asarray(b, dtype=np.uint16)
    return b.size > 0 and int(np.max(b & 0x7FFF)) >= 0x7F80


def f32_has_nonfinite(x: np.ndarray) -> bool:
    x = np.asarray(x, dtype=np.float32)
    return x.size > 0 and int(np.max(x.view(np.uint32) & 0x7FFFFFFF)) >= 0x7F800000


def flatten_f32(
    manifest: Manifest, arrays: dict[str, np.ndarray], out: np.ndarray | None = None
) -> np.ndarray:
    """Concatenate ``arrays`` as float32 in manifest order (checks names and shapes)."""
    flat = np.empty(manifest.numel, dtype=np.float32) if out is None else out
    for spec, start, stop in manifest.offsets():
        if spec.name not in arrays:
            raise KeyError(f"tensor {spec.name!r} of the manifest is missing")
        a = np.asarray(arrays[spec.name])
        if tuple(a.shape) != spec.shape:
            raise ValueError(
                f"tensor {spec.name!r} has shape {list(a.shape)}, manifest says {list(spec.shape)}"
            )
        flat[start:stop] = a.reshape(-1)
    return flat


def unflatten(manifest: Manifest, flat: np.ndarray) -> dict[str, np.ndarray]:
    """Views of ``flat`` per tensor, shaped as the manifest says."""
    return {
        spec.name: flat[start:stop].reshape(spec.shape) for spec, start, stop in manifest.offsets()
    }


def sha256_hex(chunks: Sequence[bytes | memoryview] | bytes | memoryview) -> str:
    h = hashlib.sha256()
    if isinstance(chunks, (bytes, memoryview)):
        h.update(chunks)
    else:
        for c in chunks:
            h.update(c)
    return h.hexdigest()
