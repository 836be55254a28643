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

An unfinished upload survives a server restart too: the session writes what it is
(``SITE.KIND.open.json``) when it opens, and appends each accepted chunk's XXH3-64 and
frame length to ``SITE.KIND.sums``. When the round reopens after a restart,
``resume_sessions`` checks the slot's chunks against those sums and rebuilds the stream
digest of the prefix that matches; the site carries on from the next chunk instead of
chunk 0 (for a 3.6 GB pi0.5 delta, seconds instead of minutes).
"""

from __future__ import annotations

import json
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common.atomic import open_in_place, pwrite_all, write_json_atomic
from dvla.common.chunkwire import CodecDecl
from dvla.common.codec import (
    StreamDigest,
    StreamError,
    StreamFormat,
    StreamVerifier,
    check_chunk_header,
    file_digest,
    spooled_prefix,
)
from dvla.common.delta_codecs import BlockCodec, CodecError
from dvla.common.state_layout import slot_path
from dvla.common.streams import check_codec_count, check_codec_name
from dvla.common.tensors import bf16_has_nonfinite, f32_has_nonfinite
from dvla.server.aggregate import StreamingNorm
from dvla.server.sites import FederationError

_SUM = struct.Struct("<QI")  # per accepted chunk: its raw XXH3-64 and frame length

log = structlog.get_logger("dvla.server")


_RECORD_FIELDS = {
    "site_id",
    "round",
    "kind",
    "sha256",
    "num_samples",
    "num_episodes",
    "metrics",
    "raw_bytes",
    "wire_bytes",
    "path",
}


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
    # The update's L2 norm summed as it landed (UploadSession.norm), for the fold: not
    # recorded on disk (a record read back has None, and the fold reads its spool).
    norm: float | None = field(default=None, compare=False)

    def to_json(self, directory: Path) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["path"] = os.path.relpath(self.path, directory)
        del d["norm"]
        return d

    @classmethod
    def from_json(cls, d: Any, directory: Path) -> UploadRecord:
        """A record read back from disk; ValueError for one that is not a record of this
        round (a torn or foreign file): its spool must be inside the uploads directory."""
        if not isinstance(d, dict) or set(d) != _RECORD_FIELDS:
            raise ValueError("not an upload record")
        path = (directory / str(d["path"])).resolve()
        if not path.is_relative_to(directory.parent.resolve()):
            raise ValueError(f"upload record points outside {directory.parent}")
        ints = ("round", "num_samples", "num_episodes", "raw_bytes", "wire_bytes")
        if not all(type(d[k]) is int for k in ints) or not all(
            isinstance(d[k], str) for k in ("site_id", "kind", "sha256")
        ):
            raise ValueError("upload record fields have the wrong types")
        metrics = d["metrics"]
        if not isinstance(metrics, dict) or not all(
            isinstance(k, str) and isinstance(v, int | float) for k, v in metrics.items()
        ):
            raise ValueError("upload record metrics are not a name -> number map")
        return cls(**{**d, "metrics": {k: float(v) for k, v in metrics.items()}, "path": path})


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
        _resume: tuple[StreamVerifier, int] | None = None,
        codec: BlockCodec | None = None,
    ) -> None:
        self.directory = directory
        # The experiment's lossy delta codec (None: a lossless stream): what each chunk
        # must declare, and what checks its records.
        self.codec = codec
        self.site_id = site_id
        self.round = round
        self.kind = kind
        self.fmt = fmt
        self.sha256 = sha256
        self.wire_dtype = wire_dtype
        self.wire_bytes = 0
        self._fd = self._sums_fd = -1
        directory.mkdir(parents=True, exist_ok=True)
        self.path = _slot(directory, site_id, kind, round)
        self.path.parent.mkdir(exist_ok=True)
        self._fd = open_in_place(self.path, fmt.total_raw_bytes)
        self.meta_path = directory / f"{site_id}.{kind}.open.json"
        self.sums_path = directory / f"{site_id}.{kind}.sums"
        if _resume is None:
            self.verifier = StreamVerifier(fmt)
            write_json_atomic(self.meta_path, self._meta())
            flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND
        else:
            self.verifier, self.wire_bytes = _resume
            flags = os.O_WRONLY | os.O_APPEND
        self._sums_fd = os.open(self.sums_path, flags, 0o600)
        # One gRPC stream at a time feeds a session (a resumed stream may overlap the
        # broken one until the server notices it is gone).
        self.stream_lock = threading.Lock()
        self._buf: bytearray | None = None  # one chunk's decode buffer while a stream runs
        # A fresh bf16 delta's norm, summed as its chunks land (a resumed one: the fold's).
        self._norm = (
            StreamingNorm(fmt.total_raw_bytes // 2)
            if _resume is None and kind == "delta" and codec is None and wire_dtype == "bfloat16"
            else None
        )

    def release_buffer(self) -> None:
        """Drop the decode buffer between streams: an idle session holds no memory."""
        self._buf = None

    def _meta(self) -> dict[str, Any]:
        f = self.fmt
        return {
            "site_id": self.site_id,
            "round": self.round,
            "kind": self.kind,
            "sha256": self.sha256.hex(),
            "wire_dtype": self.wire_dtype,
            "compression": f.compression,
            "chunk_size": f.chunk_size,
            "itemsize": f.itemsize,
            "total_raw_bytes": f.total_raw_bytes,
        }

    @property
    def committed_chunks(self) -> int:
        return self.verifier.next_seq

    def accept(
        self,
        seq: int,
        raw_offset: int,
        raw_length: int,
        frame: bytes,
        raw_xxh3_64: int,
        buf: bytearray | None = None,
        codec_decl: CodecDecl = ("", 0, 0),
    ) -> None:
        """``buf``: a decode buffer the caller lends (a pool shared by every stream);
        without one of a chunk's size the session keeps its own while a stream runs.
        ``codec_decl``: what the chunk declares of its codec (name, block size, scales)."""
        # What the chunk claims is checked against the session's format before anything
        # is sized from it: the decode buffer is one chunk of this experiment, at most.
        check_codec_name(self.codec, codec_decl, "initial" if self.kind == "initial" else "delta")
        length = check_chunk_header(
            self.fmt, self.verifier.next_seq, seq, raw_offset, raw_length, len(frame)
        )
        if self.codec is not None:
            check_codec_count(self.codec, seq, length, codec_decl[2])
        if buf is None or len(buf) < length:
            if self._buf is None:
                self._buf = bytearray(self.fmt.chunk_size)
            buf = self._buf
        raw = self.verifier.check(
            seq, raw_offset, raw_length, frame, raw_xxh3_64, memoryview(buf)[:length]
        )
        if self.codec is not None:
            try:  # scales finite, offsets in range and ascending, values finite
                self.codec.check(
                    np.frombuffer(raw, np.uint8),
                    first=raw_offset // self.codec.record_bytes,
                )
            except CodecError as err:
                raise StreamError(err.reason, f"chunk {seq}: {err}") from None
            bad = False
        else:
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
        if self._norm is not None:
            self._norm.feed(raw_offset // 2, values)
        # A short write (the disk filling up under it) must not leave a hole in the spool.
        pwrite_all(self._fd, memoryview(raw), raw_offset)
        os.write(self._sums_fd, _SUM.pack(raw_xxh3_64, len(frame)))  # after its data
        self.verifier.commit(raw)
        self.wire_bytes += len(frame)

    @property
    def norm(self) -> float | None:
        """The committed update's L2 norm, where it was summed as it landed (else None)."""
        return self._norm.norm() if self._norm is not None else None

    def finish(self, num_chunks: int, total_raw_bytes: int, sha256: bytes) -> Path:
        self.verifier.finish(num_chunks, total_raw_bytes, sha256)
        if self.sha256 and sha256 != self.sha256:  # an open may leave it to the trailer
            raise StreamError(
                "bad_digest",
                "trailer digest differs from the digest announced when the upload opened",
            )
        os.close(self._fd)
        self._fd = -1
        self._buf = None
        return self.path

    def abort(self) -> None:
        """Give the session up; what it spooled stays unrecorded (the slot is reused)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self._buf = None
        self.forget()

    def forget(self) -> None:
        """Drop what a restarted server would resume this session from (once it is
        committed or given up)."""
        if self._sums_fd >= 0:
            os.close(self._sums_fd)
            self._sums_fd = -1
        self.meta_path.unlink(missing_ok=True)
        self.sums_path.unlink(missing_ok=True)

    @classmethod
    def resume(
        cls, meta_path: Path, fmt: StreamFormat, codec: BlockCodec | None = None
    ) -> UploadSession | None:
        """The unfinished session ``meta_path`` describes, up to the first chunk whose
        spooled bytes do not match their recorded XXH3-64 (None if it is not for ``fmt``)."""
        meta = json.loads(meta_path.read_text())
        got = StreamFormat(
            meta["compression"], meta["chunk_size"], meta["itemsize"], meta["total_raw_bytes"]
        )
        if got != fmt:
            return None
        directory = meta_path.parent
        site_id, kind, round = str(meta["site_id"]), str(meta["kind"]), int(meta["round"])
        sums_path = directory / f"{site_id}.{kind}.sums"
        slot = _slot(directory, site_id, kind, round)
        sums = sums_path.read_bytes() if sums_path.exists() else b""
        whole = sums[: len(sums) // _SUM.size * _SUM.size]  # a cut-off last entry is dropped
        entries = list(_SUM.iter_unpack(whole))
        hasher, seq = StreamDigest(), 0
        for chunk in spooled_prefix(slot, fmt, (checksum for checksum, _ in entries)):
            hasher.update(chunk)
            seq += 1
        wire = sum(frame_len for _, frame_len in entries[:seq])
        with open(sums_path, "wb") as out:  # appends go on after the chunks that checked out
            out.write(whole[: seq * _SUM.size])
        return cls(
            directory,
            site_id,
            round,
            kind,
            fmt,
            bytes.fromhex(meta["sha256"]),
            str(meta["wire_dtype"]),
            _resume=(StreamVerifier(fmt, seq, hasher), wire),
            codec=codec,
        )


def _slot(directory: Path, site_id: str, kind: str, round: int) -> Path:
    """The spool slot of an upload whose round directory is ``directory`` (the slots are
    beside the round directories: StateLayout)."""
    return slot_path(directory.parent, site_id, kind, round)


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
        try:
            rec = UploadRecord.from_json(json.loads(p.read_text()), directory)
        except (OSError, ValueError) as err:
            log.warning("upload.record_dropped", path=p.name, error=str(err)[:200])
            p.unlink(missing_ok=True)
            continue
        if not rec.path.exists():
            continue
        if file_digest(rec.path, chunk_size).hex() != rec.sha256:
            log.warning("upload.spool_corrupt", site=rec.site_id, round=rec.round, kind=kind)
            p.unlink(missing_ok=True)
            rec.path.unlink(missing_ok=True)
            continue
        out[rec.site_id] = rec
    return out


def resume_sessions(
    directory: Path,
    kind: str,
    fmt: StreamFormat,
    skip: set[str],
    codec: BlockCodec | None = None,
) -> dict[str, UploadSession]:
    """Unfinished uploads of one round that a restarted server carries on, by site.

    ``skip``: sites whose upload is already committed (their leftovers are dropped)."""
    out: dict[str, UploadSession] = {}
    if not directory.exists():
        return out
    for meta in sorted(directory.glob(f"*.{kind}.open.json")):
        site_id = meta.name.removesuffix(f".{kind}.open.json")
        sess = None
        if site_id not in skip:
            try:
                sess = UploadSession.resume(meta, fmt, codec)
            except (OSError, ValueError, KeyError, TypeError) as err:
                log.warning("upload.resume_dropped", site=site_id, kind=kind, error=str(err))
        if sess is None:
            meta.unlink(missing_ok=True)
            (directory / f"{site_id}.{kind}.sums").unlink(missing_ok=True)
            continue
        out[site_id] = sess
        log.info(
            "upload.resumable",
            site=site_id,
            round=sess.round,
            kind=kind,
            committed_chunks=sess.committed_chunks,
            num_chunks=fmt.num_chunks,
        )
    return out


class OpenUploads:
    """The unfinished upload sessions, one per (site, round, kind) at most. Not locked:
    the federation's lock guards every call."""

    def __init__(self) -> None:
        self._by_key: dict[tuple[str, int, str], UploadSession] = {}

    def get(self, site_id: str, round: int, kind: str) -> UploadSession | None:
        return self._by_key.get((site_id, round, kind))

    def open(
        self,
        directory: Path,
        site_id: str,
        round: int,
        kind: str,
        fmt: StreamFormat,
        sha256: bytes,
        wire_dtype: str,
        start_seq: int,
        codec: BlockCodec | None = None,
    ) -> UploadSession:
        """The session a stream starting at chunk ``start_seq`` feeds: a new one at chunk
        0 (replacing an unfinished one of another update), else the unfinished one, which
        must hold exactly ``start_seq`` chunks."""
        key = (site_id, round, kind)
        sess = self._by_key.get(key)
        if sess is not None and start_seq == 0 and (not sha256 or sess.sha256 != sha256):
            sess.abort()  # a new update (or one whose digest is not told) replaces it
            sess = None
        if sess is None:
            if start_seq != 0:
                raise FederationError(
                    "ABORTED",
                    "resume_mismatch",
                    f"no unfinished upload to resume at chunk {start_seq}; start at chunk 0",
                )
            sess = UploadSession(
                directory, site_id, round, kind, fmt, sha256, wire_dtype, codec=codec
            )
            self._by_key[key] = sess
        elif start_seq != sess.committed_chunks:
            raise FederationError(
                "ABORTED",
                "resume_mismatch",
                f"upload resumes at chunk {start_seq} but the server "
                f"holds {sess.committed_chunks}; resume there",
            )
        return sess

    def carry(self, sess: UploadSession) -> None:
        """Take a session a restarted server resumed (one already open is kept)."""
        self._by_key.setdefault((sess.site_id, sess.round, sess.kind), sess)

    def discard(self, sess: UploadSession) -> None:
        """Forget a session that is committed or given up."""
        self._by_key.pop((sess.site_id, sess.round, sess.kind), None)
