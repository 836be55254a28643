"""Write large files with O_DIRECT: the disk reads straight from an aligned buffer.

A buffered write of a multi-GB checkpoint copies every byte into freshly allocated page
cache and then waits for writeback on fsync; on the virtual machines measured here that
ran at 0.2 GB/s (fsync included) against 1.2 GB/s with O_DIRECT, and it spent a core on
page allocation. ``DirectWriter`` gathers the bytes it is given in one aligned,
reused block and writes whole blocks; the tail is written in a padded block and the file
cut to its true length. Filesystems without O_DIRECT (tmpfs) get plain buffered writes.
"""

from __future__ import annotations

import mmap
import os
import threading
from types import TracebackType

import numpy as np

from dvla.common.atomic import pwrite_all

ALIGN = 4096
BLOCK_BYTES = 8 * 1024 * 1024

_local = threading.local()


def aligned_empty(shape: int | tuple[int, ...], dtype: np.dtype | type = np.float32) -> np.ndarray:
    """An uninitialised array whose data starts on a page: O_DIRECT writes it in place."""
    dt = np.dtype(dtype)
    n = int(np.prod(shape)) * dt.itemsize
    raw = np.empty(n + ALIGN, dtype=np.uint8)
    skip = -raw.ctypes.data % ALIGN
    return raw[skip : skip + n].view(dt).reshape(shape)


def aligned_zeros(shape: int | tuple[int, ...], dtype: np.dtype | type = np.float32) -> np.ndarray:
    a = aligned_empty(shape, dtype)
    a.fill(0)
    return a


def _block() -> memoryview:
    """One page-aligned block per thread, kept for reuse (fresh pages are slow here)."""
    buf = getattr(_local, "buf", None)
    if buf is None:
        buf = _local.buf = mmap.mmap(-1, BLOCK_BYTES)
    return memoryview(buf)


class DirectWriter:
    """A write-only file: ``write`` bytes in order, ``close`` flushes and fsyncs."""

    def __init__(self, path: os.PathLike[str] | str) -> None:
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
        direct = getattr(os, "O_DIRECT", 0)
        self.direct = False
        if direct:
            try:
                self._fd = os.open(path, flags | direct, 0o644)
                self.direct = True
            except OSError:
                pass
        if not self.direct:
            self._fd = os.open(path, flags, 0o644)
        self._buf = _block()
        self._fill = 0  # bytes gathered in the block
        self._pos = 0  # file offset of the block
        self.size = 0

    def write(self, data: bytes | memoryview) -> None:
        mv = memoryview(data).cast("B")
        self.size += len(mv)
        aligned = (
            self.direct
            and not self._fill % ALIGN
            and len(mv) >= ALIGN
            and not np.frombuffer(mv, dtype=np.uint8).ctypes.data % ALIGN
        )
        if aligned:
            if self._fill:  # whole pages gathered so far (a header) go first
                self._flush(self._fill)
            # A page-aligned source at a page-aligned offset: the disk reads it in place.
            whole = len(mv) // ALIGN * ALIGN
            pwrite_all(self._fd, mv[:whole], self._pos)
            self._pos += whole
            mv = mv[whole:]
        while len(mv):
            n = min(len(mv), BLOCK_BYTES - self._fill)
            self._buf[self._fill : self._fill + n] = mv[:n]
            self._fill += n
            mv = mv[n:]
            if self._fill == BLOCK_BYTES:
                self._flush(BLOCK_BYTES)

    def _flush(self, length: int) -> None:
        pwrite_all(self._fd, self._buf[:length], self._pos)
        self._pos += length
        self._fill = 0

    def close(self) -> None:
        if self._fd < 0:
            return
        try:
            if self._fill:
                tail = self._fill
                padded = -(-tail // ALIGN) * ALIGN if self.direct else tail
                self._buf[tail:padded] = bytes(padded - tail)
                self._flush(padded)
                os.ftruncate(self._fd, self.size)
            os.fsync(self._fd)
        finally:
            os.close(self._fd)
            self._fd = -1

    def abort(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> DirectWriter:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()
