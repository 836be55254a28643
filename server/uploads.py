"""Upload sessions: a site's stream of chunks, validated and spooled to disk.

Each chunk is checked on its own (order, span, size, zstd bound, XXH3-64, and no NaN/Inf in
the values) and written at its raw offset in the site's spool slot. Only a stream whose
trailer and stream digest match gets a record in the round's directory: a site that dies
mid-upload never reaches the aggregation. A broken stream keeps its session, so the site
resumes at the next chunk instead of sending everything again.

Spool slots (``uploads/slots/SITE.KIND.PARITY.bin``, the parity of the round) are rewritten
in place round after round: their page cache is reused, where a new file per round cost
more in page allocation than decoding the chunks. Two parities keep the slot of a round
whose checkpoint may still be in flight apart from the next round's. Spool data is not
fsynced: the record names the upload's stream digest, and a restarted server checks every spool
against it before the upload counts again (a spool cut short by a machine crash is dropped
and its site sends it again).
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common.atomic import open_in_place, write_json_atomic
from dvla.common.codec import StreamError, StreamFormat, StreamVerifier, file_digest
from dvla.common.tensors import bf16_has_nonfinite, f32_has_nonfinite

log = structlog.get_logger("dvla.server")


@dataclass
class UploadRecord:
    """A committed upload, as recorded next to its spool file."""

    site_id: str
    round: int
    kind: str  # "initial" | "delta"
    sha256: str
    num_samples: int
    num_episodes: int
    metrics: dict[str, float]
    raw_bytes: int
    wire_bytes: int
    path: Path = field(default=Path())

    def to_json(self, directory: Path) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["path"] = os.path.relpath(self.path, directory)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], directory: Path) -> UploadRecord:
        d = dict(d)
        d["path"] = directory / d["path"]
        return cls(**d)


_local = threading.local()


def _scratch(length: int) -> memoryview:
    """This thread's buffer for decoding one chunk (reused: fresh pages are slow here)."""
    buf: bytearray | None = getattr(_local, "buf", None)
    if buf is None or len(buf) < length:
        buf = _local.buf = bytearray(length)
    return memoryview(buf)[:length]


class UploadSession:
    """One (site, round, kind) upload, possibly spanning several gRPC streams."""

    def __init__(
        self,
        directory: Path,
        site_id: str,
        round: int,
        kind: str,
        fmt: StreamFormat,
        sha256: bytes,
        wire_dtype: str,
    ) -> None:
        self.directory = directory
        self.site_id = site_id
        self.round = round
        self.kind = kind
        self.fmt = fmt
        self.sha256 = sha256
        self.wire_dtype = wire_dtype
        self.wire_bytes = 0
        directory.mkdir(parents=True, exist_ok=True)
        slots = directory.parent / "slots"
        slots.mkdir(exist_ok=True)
        self.path = slots / f"{site_id}.{kind}.{round % 2}.bin"
        self._fd = open_in_place(self.path, fmt.total_raw_bytes)
        self.verifier = StreamVerifier(fmt)
        # One gRPC stream at a time feeds a session (a resumed stream may overlap the
        # broken one until the server notices it is gone).
        self.stream_lock = threading.Lock()

    @property
    def committed_chunks(self) -> int:
        return self.verifier.next_seq

    def accept(
        self, seq: int, raw_offset: int, raw_length: int, frame: bytes, raw_xxh3_64: int
    ) -> None:
        raw = self.verifier.check(
            seq, raw_offset, raw_length, frame, raw_xxh3_64, _scratch(raw_length)
        )
        values = np.frombuffer(
            raw, dtype=np.uint16 if self.wire_dtype == "bfloat16" else np.float32
        )
        bad = (
            bf16_has_nonfinite(values)
            if self.wire_dtype == "bfloat16"
            else f32_has_nonfinite(values)
        )
        if bad:
            raise StreamError(
                "nonfinite", f"chunk {seq} holds NaN or Inf values; an update must be finite"
            )
        os.pwrite(self._fd, raw, raw_offset)
        self.verifier.commit(raw)
        self.wire_bytes += len(frame)

    def finish(self, num_chunks: int, total_raw_bytes: int, sha256: bytes) -> Path:
        self.verifier.finish(num_chunks, total_raw_bytes, sha256)
        if sha256 != self.sha256:
            raise StreamError(
                "bad_digest",
                "trailer digest differs from the digest announced when the upload opened",
            )
        os.close(self._fd)
        self._fd = -1
        return self.path

    def abort(self) -> None:
        """Give the session up; what it spooled stays unrecorded (the slot is reused)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def record_path(directory: Path, site_id: str, kind: str) -> Path:
    return directory / f"{site_id}.{kind}.json"


def write_record(directory: Path, rec: UploadRecord) -> None:
    write_json_atomic(record_path(directory, rec.site_id, rec.kind), rec.to_json(directory))


def load_records(directory: Path, kind: str, chunk_size: int) -> dict[str, UploadRecord]:
    """Committed uploads of one round (survives a server restart).

    Each spool is checked against the stream digest its record names; one that does not match
    (its data never reached the disk before a machine crash) is dropped with its record.
    """
    out: dict[str, UploadRecord] = {}
    if not directory.exists():
        return out
    for p in sorted(directory.glob(f"*.{kind}.json")):
        rec = UploadRecord.from_json(json.loads(p.read_text()), directory)
        if not rec.path.exists():
            continue
        if file_digest(rec.path, chunk_size).hex() != rec.sha256:
            log.warning("upload.spool_corrupt", site=rec.site_id, round=rec.round, kind=kind)
            p.unlink(missing_ok=True)
            rec.path.unlink(missing_ok=True)
            continue
        out[rec.site_id] = rec
    return out
