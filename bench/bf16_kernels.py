"""The bulk path's numba kernels against the numpy forms they stand in for, per chunk.

    python bench/bf16_kernels.py [--chunk-mib 4] [--repeat 30]

Times each operation on one chunk of ``--chunk-mib`` MiB of bfloat16 (2 Mi elements at
4 MiB), best of ``--repeat``, both ways in the same run, and prints the ratio: the cast
float32 -> bfloat16, the byte-plane split and join, and one update's term of a FedAvg
fold (over the aggregator's 64 Ki-element blocks). Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dvla.common import codec, tensors
from dvla.common.memory import tune_malloc
from dvla.server.aggregate import BLOCK_ELEMS


def best_ms(fn: Callable[[], object], repeat: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def numpy_form(fn: Callable[[], object]) -> Callable[[], object]:
    def run() -> object:
        saved, tensors.FAST_MIN = tensors.FAST_MIN, 1 << 62
        try:
            return fn()
        finally:
            tensors.FAST_MIN = saved

    return run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--chunk-mib", type=float, default=4.0)
    ap.add_argument("--repeat", type=int, default=30)
    a = ap.parse_args()
    tune_malloc()  # as the daemons run: freed chunk buffers are reused, not mapped afresh
    n = int(a.chunk_mib * (1 << 20)) // 2
    rng = np.random.default_rng(0)
    x = rng.standard_normal(n, dtype=np.float32) * np.float32(1e-3)
    bits = tensors.f32_to_bf16_bits(x)
    out16 = np.empty(n, dtype=np.uint16)
    raw = memoryview(bits).cast("B")
    planes = bytes(codec._shuffle(raw, 2))
    dest = memoryview(bytearray(len(planes)))
    acc = np.zeros(BLOCK_ELEMS, dtype=np.float32)
    weight = np.float32(0.25)

    def fold_kernel() -> None:
        k = tensors.fast_kernels(BLOCK_ELEMS)
        assert k is not None
        for s in range(0, n - BLOCK_ELEMS + 1, BLOCK_ELEMS):
            k.add_scaled_bf16(acc, bits[s : s + BLOCK_ELEMS], np.float32(1), weight, False, False)

    def fold_numpy() -> None:  # aggregate._Block.mean's passes for one update
        u = np.empty(BLOCK_ELEMS, dtype=np.uint32)
        for s in range(0, n - BLOCK_ELEMS + 1, BLOCK_ELEMS):
            u[...] = bits[s : s + BLOCK_ELEMS]
            u <<= 16
            f = u.view(np.float32)
            f *= weight
            acc.__iadd__(f)

    cases: list[tuple[str, Callable[[], object], Callable[[], object]]] = [
        (
            "cast float32 -> bf16",
            lambda: tensors.f32_to_bf16_bits(x, out=out16),
            numpy_form(lambda: tensors.f32_to_bf16_bits(x, out=out16)),
        ),
        (
            "byte planes: split",
            lambda: codec._shuffle(raw, 2),
            numpy_form(lambda: codec._shuffle(raw, 2)),
        ),
        (
            "byte planes: join",
            lambda: codec._unshuffle(planes, 2, dest),
            numpy_form(lambda: codec._unshuffle(planes, 2, dest)),
        ),
        ("fold: one update's term", fold_kernel, fold_numpy),
    ]
    print(f"one chunk: {n * 2 / (1 << 20):.1f} MiB of bf16 ({n} elements), best of {a.repeat}")
    print(f"{'operation':<26} {'numpy ms':>9} {'kernel ms':>9} {'speed-up':>8}")
    for name, kernel, numpy_fn in cases:
        k_ms, n_ms = best_ms(kernel, a.repeat), best_ms(numpy_fn, a.repeat)
        print(f"{name:<26} {n_ms:>9.2f} {k_ms:>9.2f} {n_ms / k_ms:>7.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
