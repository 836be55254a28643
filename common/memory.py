"""Keep chunk-sized buffers in the process heap instead of returning them to the OS.

glibc serves allocations above its mmap threshold (128 KiB at start) with fresh mmaps and
unmaps them on free, so every 4 MiB chunk buffer page-faults in anew. On machines where a
page fault is slow (measured here: a fresh 50 MB numpy array costs 0.2-0.3 s, a reused one
0.01 s) that halves stream throughput. Raising the threshold to glibc's maximum (32 MiB)
and the trim threshold keeps those buffers for reuse; model-sized arrays stay mmapped.

Each thread that allocates gets its own arena, and each arena keeps up to the trim
threshold of free chunk buffers: with a dozen gRPC, codec and coordinator threads that was
about 150 MB of the server's RSS at 100M parameters. Two arenas bring the server's peak
from master + 315-335 MB to master + 185-195 MB (bench/transport.py) with no measurable
change in round time.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8


def tune_malloc(
    mmap_threshold: int = 32 * 1024 * 1024,
    trim_threshold: int = 64 * 1024 * 1024,
    arena_max: int = 2,
) -> bool:
    """Best effort; False where the C library is not glibc. Call it before threads start."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    ok = mallopt(_M_ARENA_MAX, arena_max) == 1 and ok
    return mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1 and ok


_trim: list[object] = []  # glibc's malloc_trim once looked up; [None] without glibc


def release_free_heap() -> None:
    """Give the heap's free pages back to the OS (glibc's ``malloc_trim``; best effort).

    With the thresholds above, chunk buffers freed by many streams at once stay in the
    heap: a server with 32 sites at 10 M parameters peaked at 650-662 MB beside a 38 MB
    master, 477 MB when it trimmed after each upload stream (a few ms each here).
    """
    if not _trim:
        name = ctypes.util.find_library("c")
        try:
            _trim.append(ctypes.CDLL(name).malloc_trim if name else None)
        except (OSError, AttributeError):
            _trim.append(None)
    fn = _trim[0]
    if callable(fn):
        fn(0)
