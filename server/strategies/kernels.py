"""Fused float32 kernels for the strategies whose numpy form costs more than the mean.

A server optimizer step reads and writes the master and both moments: 24 bytes a
parameter of memory traffic that no numpy rewrite avoids, plus eleven in-cache passes
(one ufunc each) that a fused loop does not need. Numba compiles each step into one
vectorised loop, memory-bound (measured here: 1.1-1.2 ns/param against 2.7-3.6 for the
numpy passes). The sorting network of the robust aggregators runs on tiles of columns
that stay in L1, with no ufunc call per comparator.

Every kernel does the same float32 operations in the same order as the numpy form it
replaces (no fastmath, so no reassociation and no fused multiply-add): the results are
bit-identical, and ``tests/unit/test_kernels.py`` holds the numpy forms to prove it.

Imported only by the strategies that need it (numba costs about 70 MB of resident memory;
a FedAvg server loads it only for the bulk path's kernels, common/bf16_kernels.py, at
scale). Compiled code is cached beside this file (or in
numba's user cache), so only the first server on a machine compiles (about 2 s).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np


def _kernel(signature: str) -> Any:
    """Eagerly compiled for one float32 signature, cached on disk; IEEE float semantics
    (no fastmath) and numpy's error model (no zero-division check, so loops vectorise)."""
    return numba.njit(signature, nogil=True, cache=True, boundscheck=False, error_model="numpy")


FEDOPT_VARIANTS = ("fedadam", "fedyogi", "fedadagrad")  # the ``variant`` of fedopt_step


# (variant, master, m, v, delta, beta1, 1 - beta1, beta2, 1 - beta2, lr, tau). The branch on
# the variant is loop-invariant: LLVM hoists it, and each variant's loop vectorises on its own
# (measured: as fast as three separate kernels).
@_kernel("void(i8, f4[::1], f4[::1], f4[::1], f4[::1], f4, f4, f4, f4, f4, f4)")
def fedopt_step(variant, x, m, v, d, b1, c1, b2, c2, lr, tau):  # type: ignore[no-untyped-def]
    for i in range(x.size):
        di = d[i]
        mi = m[i] * b1 + di * c1
        sq = di * di
        vi = v[i]
        if variant == 0:  # FedAdam
            vi = vi * b2 + sq * c2
        elif variant == 1:  # FedYogi: v -= (1 - beta2) * sq * sign(v - sq); copysign
            # differs from sign only where v == sq > 0 exactly (sign is 0 there).
            vi = vi - math.copysign(sq, vi - sq) * c2
        else:  # FedAdagrad
            vi = vi + sq
        m[i] = mi
        v[i] = vi
        x[i] = x[i] + (mi / (np.sqrt(vi) + tau)) * lr


# (master, momentum, delta, momentum coefficient, server lr), all float32.
@_kernel("void(f4[::1], f4[::1], f4[::1], f4, f4)")
def fedavgm_step(x, v, d, mu, lr):  # type: ignore[no-untyped-def]
    for i in range(x.size):
        vi = v[i] * mu + d[i]
        v[i] = vi
        x[i] = x[i] + vi * lr


_TILE = 1024  # columns per tile: a comparator's two rows stay in L1 (measured fastest)


@_kernel("void(f4[:, ::1], i8[:, ::1])")
def compare_exchange(a, pairs):  # type: ignore[no-untyped-def]
    """Apply the comparators ``pairs`` (row i gets the min, row j the max) to every column
    of ``a`` (rows x columns), in place, one tile of columns at a time."""
    cols = a.shape[1]
    for t0 in range(0, cols, _TILE):
        t1 = min(t0 + _TILE, cols)
        for p in range(pairs.shape[0]):
            ri = a[pairs[p, 0], t0:t1]
            rj = a[pairs[p, 1], t0:t1]
            for c in range(t1 - t0):
                x = ri[c]
                y = rj[c]
                ri[c] = min(x, y)
                rj[c] = max(x, y)


@_kernel("void(f4[::1], f4[:, ::1], i8, i8, f4, f4)")
def fold_rows(x, a, lo, hi, scale, lr):  # type: ignore[no-untyped-def]
    """``x += (sum of rows lo..hi of a, in row order) * scale * lr``; row ``lo`` of ``a``
    is overwritten by the running sum."""
    acc = a[lo]
    for r in range(lo + 1, hi + 1):
        row = a[r]
        for c in range(acc.size):
            acc[c] += row[c]
    for c in range(acc.size):
        x[c] += (acc[c] * scale) * lr
