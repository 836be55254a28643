"""The round's broadcast: the bfloat16 image of the float32 master, encoded once.

Encoding (cast + compression) happens once per round, not once per site: the frames go to
a spool file with an in-memory index, and every Download stream (and every resumed one)
reads them from there. Memory stays bounded: the cast is done chunk by chunk. The file is
not fsynced: a restarted server builds the broadcast again from its checkpoint.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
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
from dvla.common.tensors import f32_to_bf16_bits


@dataclass
class BroadcastImage:
    round: int
    path: Path
    fmt: StreamFormat
    sha256: bytes
    wire_bytes: int
    # (file offset, frame length, raw xxh3-64) per chunk
    index: list[tuple[int, int, int]] = field(default_factory=list)

    def chunks(self, start_seq: int = 0) -> Iterator[EncodedChunk]:
        with open(self.path, "rb") as f:
            for seq in range(start_seq, len(self.index)):
                off, length, checksum = self.index[seq]
                f.seek(off)
                frame = f.read(length)
                raw_off, raw_len = self.fmt.chunk_span(seq)
                yield EncodedChunk(seq, raw_off, raw_len, frame, checksum)


def build_broadcast(
    master: np.ndarray,
    round: int,
    path: Path,
    fmt: StreamFormat,
    *,
    level: int | None,
    threads: int = 2,
) -> BroadcastImage:
    """Encode ``master`` as round ``round``'s broadcast stream of ``fmt`` (the scope's
    ``broadcast`` format: bfloat16, so two bytes per element) into ``path``
    (``StateLayout.broadcast_frames``: one file per parity of the round, rewritten in place:
    their page cache is reused, where a new file per round paid for fresh pages)."""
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
        return f32_to_bf16_bits(master[a : a + per_chunk]).tobytes()

    image = BroadcastImage(round, path, fmt, b"", 0)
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
            image.index.append((pos, len(ch.frame), ch.raw_xxh3_64))
            pos += len(ch.frame)
        if os.fstat(fd).st_size > pos:
            os.ftruncate(fd, pos)
    finally:
        os.close(fd)
    image.sha256 = sha.digest()
    image.wire_bytes = pos
    return image
