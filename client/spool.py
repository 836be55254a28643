"""The site's spool: each round's delta is written here before it is uploaded.

A site whose process restarts mid-upload finds its delta (and the digest of the global it
was trained from) and resumes the upload instead of training the round again. The global
scope being downloaded is spooled too, chunk by chunk, so a restart mid-download resumes
at the first chunk it lacks.

A delta is uploaded while it is cast: ``Spool.start`` casts and spools it on its own
thread and the upload reads each chunk from the spool (its page cache) once it is there,
so the cast overlaps the upload instead of preceding it (2.4 s per round at 0.39 B
parameters with two sites on two cores). The stream digest is known only once the last
chunk is cast: such an upload opens without one and its trailer carries it.

Nothing bulky is fsynced (fsyncing a 200 MB delta every round cost seconds on the disks
measured here): the small JSON beside each spool is written atomically and names the
stream digest of the data, and a spool is only used after its data matches it.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from dvla.common.atomic import open_in_place, pwrite_all, write_json_atomic
from dvla.common.codec import StreamDigest, StreamFormat, file_digest, ordered_map, spooled_prefix
from dvla.common.pipeline import OrderedWorker

# Cast chunks a DeltaWriter keeps for the upload (4 MiB each at the default chunk size).
RECENT_CHUNKS = 4


@dataclass
class SpooledDelta:
    round: int
    global_sha256: str  # the broadcast the delta was trained from
    sha256: str  # of the bf16 stream
    num_samples: int
    num_episodes: int
    metrics: dict[str, float]
    path: Path

    def read_chunk(self, fmt: StreamFormat, seq: int) -> bytes:
        """Raw bytes of chunk ``seq``, read from the spool (its page cache, just written):
        the upload never holds more of the delta than the chunks it is encoding."""
        return _read_chunk(self.path, fmt, seq)

    def digest_now(self) -> bytes | None:
        return bytes.fromhex(self.sha256)

    def digest(self) -> bytes:
        return bytes.fromhex(self.sha256)

    def raise_failure(self) -> None:
        return None


def _read_chunk(path: Path, fmt: StreamFormat, seq: int) -> bytes:
    off, length = fmt.chunk_span(seq)
    fd = os.open(path, os.O_RDONLY)
    try:
        data = os.pread(fd, length, off)
    finally:
        os.close(fd)
    if len(data) != length:
        raise OSError(f"{path}: chunk {seq} is cut short ({len(data)} of {length} B)")
    return data


class DeltaSource(Protocol):
    """What an upload reads a delta from: a finished spool, or one still being written."""

    round: int
    num_samples: int
    num_episodes: int
    metrics: dict[str, float]

    def read_chunk(self, fmt: StreamFormat, seq: int) -> bytes | memoryview: ...

    def digest_now(self) -> bytes | None:
        """The stream digest, or None while chunks are still being cast."""
        ...

    def digest(self) -> bytes:
        """The stream digest, once every chunk is spooled (waits for it)."""
        ...

    def raise_failure(self) -> None:
        """Raise what stopped the delta's cast or spool, if anything did (an upload
        stream reading it ends with gRPC's own error instead)."""
        ...


class DeltaWriter:
    """A delta being cast and spooled on its own thread (``Spool.start``).

    ``read_chunk`` waits until the chunk is in the spool file, so an upload follows the
    cast chunk by chunk, and hands out the cast bytes themselves while they are among the
    last ``RECENT_CHUNKS`` it has not read (a chunk the cast ran further ahead of is read
    back from the file, as on a retry); the meta that lets a restarted process resume is
    written once the last chunk is, with the digest taken on the way. A cast or disk
    error is raised to whoever reads next.
    """

    def __init__(
        self,
        fmt: StreamFormat,
        chunk: Callable[[int], memoryview],
        data: Path,
        meta: Path,
        info: dict[str, Any],
        threads: int,
        on_done: Callable[[], None],
        before_meta: Callable[[], None] | None = None,
    ) -> None:
        self.fmt = fmt
        # Called once every chunk is out, before the digest that lets the upload commit
        # and the meta that lets a restart re-send the delta (the codec's error-feedback
        # residual is recorded there).
        self._before_meta = before_meta
        self.path = data
        self.round = int(info["round"])
        self.num_samples = int(info["num_samples"])
        self.num_episodes = int(info["num_episodes"])
        self.metrics = dict(info["metrics"])
        self._chunk, self._meta, self._info = chunk, meta, info
        self._threads, self._on_done = threads, on_done
        self._cond = threading.Condition()
        self._written = 0  # chunks whose bytes are in the file, in order
        # Written chunks the upload has not read yet, at most RECENT_CHUNKS: reading them
        # back from the page cache copied the whole delta once more per round.
        self._recent: dict[int, memoryview] = {}
        self._error: BaseException | None = None
        self._digest: bytes | None = None  # the stream digest, once every chunk is hashed
        self._done: SpooledDelta | None = None
        self.seconds: float | None = None  # casting and spooling took, once done
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="dvla-delta", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            done = self._write()
        except BaseException as err:  # raised to the reader
            with self._cond:
                self._error = err
                self._cond.notify_all()
            return
        with self._cond:
            self.seconds = time.perf_counter() - self._t0
            self._done = done
            self._cond.notify_all()

    def _written_to(self, seq: int, raw: memoryview) -> None:
        with self._cond:
            self._written = seq + 1
            if len(self._recent) < RECENT_CHUNKS:
                self._recent[seq] = raw
            self._cond.notify_all()

    def _write(self) -> SpooledDelta:
        fmt = self.fmt
        digest = StreamDigest()
        fd = open_in_place(self.path, fmt.total_raw_bytes)

        # The writes go on their own thread, beside the casts and the digest: at 390 M
        # parameters here this pass took 1.24 s with them inline, 0.85-1.16 s so (the
        # casts and digest alone: 0.7 s; a busy machine).
        def put(item: tuple[int, memoryview]) -> None:
            seq, raw = item
            pwrite_all(fd, raw, fmt.chunk_span(seq)[0])
            self._written_to(seq, raw)

        writer = OrderedWorker(put, name="dvla-spool")
        try:
            for seq, raw in enumerate(
                ordered_map(self._chunk, range(fmt.num_chunks), self._threads)
            ):
                digest.update(raw)  # an empty stream is one empty chunk
                writer.put((seq, raw))
            writer.finish()
        finally:
            writer.close()
            os.close(fd)
        info = {**self._info, "sha256": digest.hexdigest()}
        # Before the digest is out: the server commits the upload on its trailer, and a
        # site killed between that commit and the residual's record would start the next
        # round from the residual before this one (sent twice, this round's never).
        if self._before_meta is not None:
            self._before_meta()
        # The upload's trailer needs only the digest; it goes while the meta is written
        # (an fsync: 2-18 ms a round here at 100 M, on the upload's critical path).
        with self._cond:
            self._digest = bytes.fromhex(info["sha256"])
            self._cond.notify_all()
        write_json_atomic(self._meta, info)
        self._on_done()
        return SpooledDelta(path=self.path, **info)

    def _wait(self, ready: Callable[[], bool]) -> None:
        with self._cond:
            self._cond.wait_for(lambda: ready() or self._error is not None)
            if self._error is not None:
                raise self._error

    def read_chunk(self, fmt: StreamFormat, seq: int) -> bytes | memoryview:
        if seq >= self._written:
            self._wait(lambda: self._written > seq)
        with self._cond:
            raw = self._recent.pop(seq, None)
            for old in [q for q in self._recent if q < seq]:  # passed over (a resume)
                del self._recent[old]
        if raw is not None and fmt == self.fmt:
            return raw
        return _read_chunk(self.path, fmt, seq)

    def digest_now(self) -> bytes | None:
        return self._digest

    def wait(self) -> SpooledDelta:
        """The finished spool (waits for the last chunk and the meta)."""
        self._wait(lambda: self._done is not None)
        assert self._done is not None
        return self._done

    def digest(self) -> bytes:
        self._wait(lambda: self._digest is not None)
        assert self._digest is not None
        return self._digest

    def raise_failure(self) -> None:
        if self._error is not None:
            raise self._error

    def join(self) -> None:
        """Wait until the writer stopped, done or failed (it reads the backend's delta
        and writes the spool slot: the next round must not start under it)."""
        self._thread.join()


class Spool:
    # One slot: a restart only resumes the round it was in, and the previous round's
    # upload has ended before the next delta is written. A second slot cost 2 bytes/param
    # of disk (6.7 GB per site at 3.35 B parameters) for nothing.
    def __init__(self, state_dir: Path, chunk_size: int, keep: int = 1) -> None:
        self.chunk_size = chunk_size  # the stream digest's chunking
        self.dir = state_dir / "spool"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keep = keep

    def _paths(self, round: int) -> tuple[Path, Path]:
        # The data files are slots reused round after round, rewritten in place: a new
        # file every round cost 0.7 s of page-cache allocation per 200 MB here, a rewrite
        # 0.06 s. A slot's meta is removed before its data is rewritten.
        slot = round % max(1, self.keep)
        return self.dir / f"slot-{slot}.delta.bf16", self.dir / f"round-{round:06d}.delta.json"

    def start(
        self,
        round: int,
        fmt: StreamFormat,
        chunk: Callable[[int], memoryview],
        *,
        global_sha256: str,
        num_samples: int,
        num_episodes: int,
        metrics: dict[str, float],
        threads: int = 2,
        before_meta: Callable[[], None] | None = None,
    ) -> DeltaWriter:
        """Start writing the stream whose chunk ``seq`` is ``chunk(seq)`` (produced ahead
        on ``threads`` threads, in the background), and its meta once it is whole
        (``before_meta`` before that, and before the digest is handed out)."""
        data, meta = self._paths(round)
        for m in self.dir.glob("round-*.delta.json"):  # metas naming this slot's data
            if self._paths(int(m.name[6:12]))[0] == data:
                m.unlink(missing_ok=True)
        info: dict[str, Any] = {
            "round": round,
            "global_sha256": global_sha256,
            "num_samples": num_samples,
            "num_episodes": num_episodes,
            "metrics": metrics,
        }
        return DeltaWriter(fmt, chunk, data, meta, info, threads, self._prune, before_meta)

    def put(
        self,
        round: int,
        fmt: StreamFormat,
        chunk: Callable[[int], memoryview],
        **kw: Any,
    ) -> SpooledDelta:
        """``start``, waiting until the stream and its meta are written."""
        return self.start(round, fmt, chunk, **kw).wait()

    def get(self, round: int) -> SpooledDelta | None:
        data, meta = self._paths(round)
        if not (data.exists() and meta.exists()):
            return None
        try:
            info = json.loads(meta.read_text())
        except (OSError, ValueError):
            return None
        if file_digest(data, self.chunk_size).hex() != info.get("sha256"):
            return None  # cut short by a crash before it reached the disk: train again
        return SpooledDelta(path=data, **info)

    def _prune(self) -> None:
        metas = sorted(self.dir.glob("round-*.delta.json"))
        for m in metas[: -self.keep] if self.keep else []:
            m.unlink(missing_ok=True)


class DownloadSpool:
    """The received prefix of one round's global stream, on disk.

    Each chunk is written at its raw offset in ``round-NNNNNN.<digest>.bf16``, then its
    XXH3-64 is appended to the ``.xxh3`` side file, so a killed process leaves a prefix
    whose checksums say which chunks are whole. Nothing is fsynced: a restart re-checks
    every chunk against its checksum, and the stream digest still guards the whole.
    """

    def __init__(self, directory: Path, round: int, sha256: bytes) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        stem = f"round-{round:06d}.{sha256[:8].hex()}"
        # One data file for every round, rewritten in place (its pages are reused); the
        # checksum file names the round and broadcast whose chunks it vouches for.
        self.data = directory / "global.bf16"
        self.sums = directory / f"{stem}.xxh3"
        for old in directory.iterdir():  # another round's (or broadcast's) leftovers
            if old != self.data and old.name.split(".")[:2] != stem.split("."):
                old.unlink(missing_ok=True)
        self._fd = -1
        self._sums_fd = -1

    def load(self, fmt: StreamFormat) -> Iterator[memoryview]:
        """The whole chunks spooled so far, in order (each in one reused buffer, valid
        until the next is read)."""
        try:
            sums = self.sums.read_bytes()
        except OSError:
            return iter(())
        wanted = (w for (w,) in struct.iter_unpack("<Q", sums[: len(sums) // 8 * 8]))
        return spooled_prefix(self.data, fmt, wanted)

    def open(self, fmt: StreamFormat, chunks: int) -> None:
        """Append from chunk ``chunks`` on (the spooled prefix is kept)."""
        self._fd = open_in_place(self.data, fmt.total_raw_bytes)
        self._sums_fd = os.open(self.sums, os.O_RDWR | os.O_CREAT, 0o600)
        os.ftruncate(self._sums_fd, chunks * 8)
        os.lseek(self._sums_fd, chunks * 8, os.SEEK_SET)

    def append(self, raw_offset: int, raw: bytes, raw_xxh3_64: int) -> None:
        pwrite_all(self._fd, memoryview(raw), raw_offset)  # a short write is no hole
        os.write(self._sums_fd, struct.pack("<Q", raw_xxh3_64))

    def close(self) -> None:
        for fd in (self._fd, self._sums_fd):
            if fd >= 0:
                os.close(fd)
        self._fd = self._sums_fd = -1

    def discard(self) -> None:
        """Forget the spooled chunks (the data file stays, for the next round to reuse)."""
        self.close()
        self.sums.unlink(missing_ok=True)
