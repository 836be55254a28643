"""The site's error-feedback residual: what its lossy delta codec has not sent yet.

With ``error_feedback`` a site codes ``delta + residual`` and keeps
``(delta + residual) - decode(code)`` for the next round (Seide et al., 2014;
Karimireddy et al., 2019), so what one round's code drops is sent in a later round
instead of lost. The residual is float32, the scope's size, in two files of the spool
directory used in turn, and ``residual.json`` (written atomically) names the last two with
the round whose encode produced each and their stream digest.

Round ``R`` always starts from the newest residual of a round before ``R``, and writes the
other file. So a site killed anywhere in round ``R`` (before its delta is spooled, while
it uploads, or after) and started again takes the same residual as the first attempt: a
retrained round codes the same ``delta + residual`` and the resumed run stays bit-identical
to one that was never stopped. The residual is recorded before the delta's stream digest
is handed to the upload (the server commits on it) and before its meta, so a delta the
server may have counted, or that a restarted site re-sends, has its residual on record.

Nothing bulky is fsynced (as for the spool): a residual file whose bytes do not match the
digest on record (a machine crash) is dropped with ``residual.lost`` and the next round
starts from zero, which costs what the lost residual held, not correctness.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common.atomic import write_json_atomic
from dvla.common.codec import file_digest
from dvla.common.delta_codecs import BlockCodec

log = structlog.get_logger("dvla.client")
POINTER = "residual.json"
FILES = ("residual-0.f32", "residual-1.f32")


class ResidualStore:
    """The residual files of one site's spool directory for one codec and scope size."""

    def __init__(self, directory: Path, codec: BlockCodec, numel: int, chunk_size: int) -> None:
        self.dir = directory
        self.codec = codec
        self.numel = numel
        self.chunk_size = chunk_size  # the digest's chunking
        self.dir.mkdir(parents=True, exist_ok=True)

    @property
    def _key(self) -> str:
        # A residual is only carried over to the same codec and scope (and the chunking
        # its digest is taken in: another transfer.chunk_size_bytes resets it, rather
        # than reading as a lost residual).
        return f"{self.codec.describe()}; {self.numel} elements; digest chunks {self.chunk_size}"

    def _entries(self) -> list[dict[str, Any]]:
        try:
            d = json.loads((self.dir / POINTER).read_text())
        except FileNotFoundError:
            return []
        except (OSError, ValueError) as err:
            log.warning("residual.lost", reason="unreadable record", error=str(err))
            return []
        entries = d.get("entries") if isinstance(d, dict) else None
        if not isinstance(entries, list) or d.get("codec") != self._key:
            if entries:
                log.warning("residual.reset", reason="another codec or scope size")
            return []
        return [
            e
            for e in entries
            if isinstance(e, dict)
            and type(e.get("round")) is int
            and e.get("file") in FILES
            and isinstance(e.get("sha256"), str)
        ]

    def base(self, round: int) -> tuple[dict[str, Any] | None, np.ndarray | None]:
        """The residual round ``round`` starts from (its record and a read-only map of it),
        or (None, None): zero, the first round or after a loss."""
        before = [e for e in self._entries() if e["round"] < round]
        if not before:
            return None, None
        entry = max(before, key=lambda e: e["round"])
        path = self.dir / entry["file"]
        try:
            ok = os.path.getsize(path) == 4 * self.numel and (
                file_digest(path, self.chunk_size).hex() == entry["sha256"]
            )
        except OSError:
            ok = False
        if not ok:
            log.warning(
                "residual.lost", round=entry["round"], reason="its bytes do not match the record"
            )
            return None, None
        if not self.numel:
            return entry, np.zeros(0, np.float32)
        return entry, np.memmap(path, dtype=np.float32, mode="r", shape=(self.numel,))

    def begin(
        self, round: int
    ) -> tuple[dict[str, Any] | None, np.ndarray | None, np.ndarray, Path]:
        """(base record, base residual or None, the new residual to fill, its file) for
        round ``round``'s encode; the new one goes to the file the base is not in."""
        entry, base = self.base(round)
        name = FILES[1] if entry is not None and entry["file"] == FILES[0] else FILES[0]
        path = self.dir / name
        with open(path, "wb") as f:  # sized up front; every element is written by the encode
            f.truncate(4 * self.numel)
        out = (
            np.memmap(path, dtype=np.float32, mode="r+", shape=(self.numel,))
            if self.numel
            else np.zeros(0, np.float32)
        )
        return entry, base, out, path

    def commit(self, round: int, base: dict[str, Any] | None, out: np.ndarray, path: Path) -> None:
        """Record round ``round``'s residual (after its last element is written)."""
        # No flush: the digest reads the page cache the map wrote into, and a flush is an
        # msync of 4 B/param (0.19 s per 100 MB here), now before the upload's trailer.
        # A machine crash that loses the bytes shows as a digest mismatch: residual.lost.
        entry = {
            "round": round,
            "file": path.name,
            "sha256": file_digest(path, self.chunk_size).hex(),
        }
        entries = [entry] + ([base] if base is not None else [])
        write_json_atomic(self.dir / POINTER, {"codec": self._key, "entries": entries})
        log.debug("residual.saved", round=round, file=path.name)
