"""The round's broadcast: the bfloat16 image of the float32 master, encoded once.

Encoding (cast + compression) happens once per round, not once per site: the frames go to
a spool file with an in-memory index, and every Download stream (and every resumed one)
reads them from there. Memory stays bounded: the cast is done chunk by chunk. The file is
not fsynced: a restarted server builds the broadcast again from its checkpoint.

A broadcast is served while it is built: the coordinator opens the next round as soon as
the last one closes and encodes its broadcast behind the fold of the master (a
``Watermark``), so sites receive chunk 0 while the server still folds the last blocks.
Each chunk is published once its frame is in the file; a reader waits for the next one.
The stream digest is known only at the end: the round plan and the download header carry
it once the image is complete, the download trailer always does (a site checks its
stream against the trailer, and against the plan where the plan names one).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dvla.common.codec import (
    ChunkEncoder,
    EncodedChunk,
    StreamDigest,
    StreamFormat,
    ordered_map,
)
from dvla.common.pipeline import Watermark
from dvla.common.tensors import f32_to_bf16_bits


class BroadcastFailed(RuntimeError):
    """The broadcast could not be built (its download streams end with this)."""


@dataclass
class BroadcastImage:
    round: int
    path: Path
    fmt: StreamFormat
    sha256: bytes  # b"" until the image is complete
    wire_bytes: int  # 0 until the image is complete
    # (file offset, frame length, raw xxh3-64) per published chunk
    index: list[tuple[int, int, int]] = field(default_factory=list)
    complete: bool = False
    error: str = ""
    _cond: threading.Condition = field(default_factory=threading.Condition, repr=False)

    def publish(self, offset: int, length: int, raw_xxh3_64: int) -> None:
        """The next chunk's frame is in the file at ``offset``."""
        with self._cond:
            self.index.append((offset, length, raw_xxh3_64))
            self._cond.notify_all()

    def finish(self, sha256: bytes, wire_bytes: int) -> None:
        with self._cond:
            self.sha256, self.wire_bytes, self.complete = sha256, wire_bytes, True
            self._cond.notify_all()

    def fail(self, why: str) -> None:
        with self._cond:
            self.error = why or "the broadcast could not be built"
            self._cond.notify_all()

    def _wait(self, ready: Callable[[], bool], alive: Callable[[], bool]) -> None:
        with self._cond:
            while not ready():
                if self.error:
                    raise BroadcastFailed(f"round {self.round}'s broadcast: {self.error}")
                if not alive():
                    raise BroadcastFailed(f"round {self.round}'s broadcast: the reader went")
                self._cond.wait(timeout=1.0)  # re-checks alive(): a reader may be cancelled

    def wait_complete(self, alive: Callable[[], bool] = lambda: True) -> bytes:
        """The stream digest, once every chunk is published."""
        self._wait(lambda: self.complete, alive)
        return self.sha256

    def chunks(
        self, start_seq: int = 0, alive: Callable[[], bool] = lambda: True
    ) -> Iterator[EncodedChunk]:
        """Chunks ``start_seq..`` in order, each as soon as it is published."""
        # Unbuffered reads at each frame's offset: a buffered reader reads ahead, into
        # bytes the encoder has not written yet (the file is rewritten in place).
        fd = -1
        try:
            for seq in range(start_seq, self.fmt.num_chunks):
                if seq >= len(self.index):
                    self._wait(lambda seq=seq: len(self.index) > seq, alive)  # type: ignore[misc]
                if fd < 0:  # the encoder makes the file: open it once a chunk is in it
                    fd = os.open(self.path, os.O_RDONLY)
                off, length, checksum = self.index[seq]
                frame = os.pread(fd, length, off)
                if len(frame) != length:
                    raise BroadcastFailed(f"round {self.round}'s broadcast file is cut short")
                raw_off, raw_len = self.fmt.chunk_span(seq)
                yield EncodedChunk(seq, raw_off, raw_len, frame, checksum)
        finally:
            if fd >= 0:
                os.close(fd)


def build_broadcast(
    master: np.ndarray,
    round: int,
    path: Path,
    fmt: StreamFormat,
    *,
    level: int | None,
    threads: int = 2,
    final: Watermark | None = None,
    image: BroadcastImage | None = None,
) -> BroadcastImage:
    """Encode ``master`` as round ``round``'s broadcast stream of ``fmt`` (the scope's
    ``broadcast`` format: bfloat16, so two bytes per element) into ``path``
    (``StateLayout.broadcast_frames``: one file per parity of the round, rewritten in place:
    their page cache is reused, where a new file per round paid for fresh pages).

    With ``final``, the master is still being folded: each chunk is cast once the
    watermark has passed it, so the encode follows the fold instead of waiting for it.
    With ``image`` (made by the caller, perhaps already served), the chunks are published
    into it as they are written; it fails, with the error, if the build does."""
    image = image if image is not None else BroadcastImage(round, path, fmt, b"", 0)
    try:
        _encode(master, image, level, threads, final)
    except BaseException as err:
        image.fail(str(err))
        raise
    return image


def _encode(
    master: np.ndarray,
    image: BroadcastImage,
    level: int | None,
    threads: int,
    final: Watermark | None,
) -> None:
    fmt, path = image.fmt, image.path
    if fmt.itemsize != 2 or fmt.total_raw_bytes != master.size * 2:
        raise ValueError(
            f"a broadcast of {master.size} parameters is {master.size * 2} bytes of "
            f"bfloat16; the format says {fmt.total_raw_bytes} bytes of {fmt.itemsize}-byte items"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    per_chunk = fmt.chunk_size // 2
    sha = StreamDigest()

    def raw(seq: int) -> bytes:
        a = seq * per_chunk
        if final is not None:
            final.wait(min(master.size, a + per_chunk))
        return f32_to_bf16_bits(master[a : a + per_chunk]).tobytes()

    enc = ChunkEncoder(fmt, level)

    def one(seq: int) -> tuple[bytes, EncodedChunk]:
        r = raw(seq)
        return r, enc.encode(seq, memoryview(r))

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        pos = 0
        for r, ch in ordered_map(one, range(fmt.num_chunks), threads):
            sha.update(r)  # the digest is of the raw stream, in order
            os.pwrite(fd, ch.frame, pos)
            image.publish(pos, len(ch.frame), ch.raw_xxh3_64)
            pos += len(ch.frame)
        if os.fstat(fd).st_size > pos:
            os.ftruncate(fd, pos)
    finally:
        os.close(fd)
    image.finish(sha.digest(), pos)
