"""One worker thread that handles a stream's items in order while the caller reads on.

Both ends of a bulk transfer use it: the server checks and spools upload chunks, the site
decodes download chunks, while the gRPC thread receives the next message. Decoding then
overlaps the transfer, since zstd, numpy and pwrite release the GIL. Measured on one
upload stream here, server side: 0.68 -> 0.80 GB/s.

A process with many streams bounds what they hold together with a ``BufferPool``: each
chunk takes a pool buffer before it is queued, so the chunks in flight are the pool's
size however many streams are open.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

_STOP = object()


class OrderedWorker:
    """``fn(item)`` for each ``put`` item, in order, on one thread.

    At most ``depth`` items wait, so memory stays bounded. The first exception stops the
    work (later items are dropped, each passed to ``drop`` if given: what it holds can be
    given back); ``put`` and ``finish`` raise it in the caller."""

    def __init__(
        self,
        fn: Callable[[Any], None],
        depth: int = 2,
        name: str = "dvla-pipe",
        drop: Callable[[Any], None] | None = None,
    ) -> None:
        self._fn = fn
        self._drop = drop
        self._q: queue.Queue[Any] = queue.Queue(depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._q.get()) is not _STOP:
            if self._error is not None:  # drain what was queued after a failure
                if self._drop is not None:
                    self._drop(item)
                continue
            try:
                self._fn(item)
            except BaseException as err:  # re-raised in the caller's thread
                self._error = err

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def put(self, item: Any) -> None:
        self._raise()
        self._q.put(item)

    def finish(self) -> None:
        """Wait until every item put so far is handled; raise the first error."""
        self.close()
        self._raise()

    def close(self) -> None:
        """Let the worker handle what is queued, and stop it (idempotent)."""
        if self._thread.is_alive():
            self._q.put(_STOP)
            self._thread.join()


class BufferPool:
    """``count`` byte buffers of ``size`` bytes, lent out and given back.

    ``take`` blocks until one is free: a stream that finds none waits (and its sender
    waits in HTTP/2 flow control), so the chunks a server decodes at once are bounded
    by the pool, not by its number of streams. Buffers are allocated on first use and
    then kept: a fresh chunk buffer page-faults anew (common/memory.py).
    """

    def __init__(self, count: int, size: int) -> None:
        if count < 1 or size < 0:
            raise ValueError(f"a pool of {count} buffers of {size} bytes; need count >= 1")
        self.size = size
        self._free: queue.LifoQueue[bytearray | None] = queue.LifoQueue()
        for _ in range(count):
            self._free.put(None)

    def take(self) -> bytearray:
        buf = self._free.get()
        return buf if buf is not None else bytearray(self.size)

    def give(self, buf: bytearray) -> None:
        self._free.put(buf)
