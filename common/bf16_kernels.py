"""Fused bfloat16 kernels for the bulk path: the cast, the byte planes and the fold.

The numpy forms in ``common/tensors.py``, ``common/codec.py`` and ``server/aggregate.py``
take one ufunc pass per operation: five for the float32 -> bfloat16 cast (round to nearest
even, NaN kept quiet), two for each byte-plane split or join, four for each update a FedAvg
block folds. Together they were a fifth of a 100 M round's CPU on this machine (perf, all
processes). Here each is one loop that LLVM vectorises. Per 4 MiB bf16 chunk (2 Mi
elements) on this 2-core VM, best of 30 (``python bench/bf16_kernels.py`` prints them):
the cast 2.6 ms -> 0.67, the plane split 0.54 -> 0.15 and join 0.69 -> 0.13, one update's
term of the fold 1.03 -> 0.24. Over whole 100 M rounds (bench/transport.py, 2 sites, three
runs each way, interleaved): steady rounds 2.35-2.42 s -> 1.90-2.09, all rounds 2.44-2.54
-> 1.97-2.13, CPU per round (server and sites) 3.64-3.76 s -> 2.86-3.13.

Every kernel does the same integer and float32 operations as the numpy form it stands in
for (no fastmath: no reassociation, no fused multiply-add), so the bytes are identical;
``tests/unit/test_bf16_kernels.py`` holds both to that, NaN, infinities and ties included.

The callers import this module only for arrays of ``tensors.FAST_MIN`` elements or more
(``tensors.fast_kernels``): numba costs 70-150 MB of resident memory (its own and LLVM's
library) and 0.7 s to load (1.7 s to compile), which a process moving a small scope (the
tests' tiny models, a demo) does not pay. Compiled code is cached beside this file (or in
numba's user cache), so only the first process on a machine compiles.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from numba import types

_U1 = types.Array(types.uint8, 1, "C")
_U2 = types.Array(types.uint16, 1, "C")
_U4 = types.Array(types.uint32, 1, "C")
_F4 = types.Array(types.float32, 1, "C")
_RO_U1 = types.Array(types.uint8, 1, "C", readonly=True)
_RO_U2 = types.Array(types.uint16, 1, "C", readonly=True)
_RO_U4 = types.Array(types.uint32, 1, "C", readonly=True)


def _kernel(*signatures: Any) -> Any:
    """Eagerly compiled for the given signatures (read-only inputs too: the bytes zstd and
    gRPC hand out are immutable), cached on disk."""
    return numba.njit(
        list(signatures), nogil=True, cache=True, boundscheck=False, error_model="numpy"
    )


@_kernel(types.void(_U4, _U2), types.void(_RO_U4, _U2))
def f32_bits_to_bf16(u, out):  # type: ignore[no-untyped-def]
    """``out[i]``: float32 bits ``u[i]`` rounded to bfloat16, nearest even; a NaN stays a
    NaN with its top mantissa bit set (rounding could carry it into an infinity)."""
    for i in range(u.size):
        v = u[i]
        r = (v + np.uint32(0x7FFF) + ((v >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
        nan = (v >> np.uint32(16)) | np.uint32(0x0040)
        out[i] = np.uint16(nan if (v & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000) else r)


@_kernel(types.void(_U2, _U1, _U1), types.void(_RO_U2, _U1, _U1))
def split_planes(x, lo, hi):  # type: ignore[no-untyped-def]
    """The byte planes of 16-bit elements (little-endian): low bytes, then high bytes."""
    for i in range(x.size):
        v = x[i]
        lo[i] = np.uint8(v & np.uint16(0xFF))
        hi[i] = np.uint8(v >> np.uint16(8))


@_kernel(types.void(_RO_U1, _RO_U1, _U2), types.void(_U1, _U1, _U2))
def join_planes(lo, hi, out):  # type: ignore[no-untyped-def]
    """``split_planes`` undone: ``out[i] = lo[i] | hi[i] << 8``."""
    for i in range(out.size):
        out[i] = np.uint16(lo[i]) | (np.uint16(hi[i]) << np.uint16(8))


@_kernel(
    types.void(_F4, _U2, types.float32, types.float32, types.boolean, types.boolean),
    types.void(_F4, _RO_U2, types.float32, types.float32, types.boolean, types.boolean),
)
def add_scaled_bf16(acc, bits, clip, w, clipped, first):  # type: ignore[no-untyped-def]
    """``acc += (bf16 bits as float32) [* clip] * w``, the float32 operations in that
    order (one update's term of a FedAvg block: numpy's cast, clip, weight, add).
    ``first``: ``acc`` is taken as zeros, whatever it holds (0 + term, as numpy's sum
    from ``np.zeros`` gives: a -0.0 term comes out +0.0), so a reused buffer needs no
    clearing pass."""
    for i in range(acc.size):
        f = np.uint32(np.uint32(bits[i]) << np.uint32(16)).view(np.float32)
        if clipped:
            f = f * clip
        acc[i] = (np.float32(0) if first else acc[i]) + f * w
