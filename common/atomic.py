"""Atomic, durable file writes: a reader sees the old file or the new one, never half."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def open_in_place(path: Path, size: int) -> int:
    """A read-write fd of ``path`` (created if missing) holding exactly ``size`` bytes.

    Spools are rewritten in place round after round: their page cache is reused, where a
    new file every round paid for fresh pages (0.7 s per 200 MB here, 0.06 s in place).
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        if os.fstat(fd).st_size != size:
            os.ftruncate(fd, size)
    except OSError:
        os.close(fd)
        raise
    return fd


def pwrite_all(fd: int, data: memoryview, offset: int) -> None:
    """``os.pwrite`` until every byte of ``data`` is at ``offset`` (writes may be short)."""
    done = 0
    while done < len(data):
        done += os.pwrite(fd, data[done:], offset + done)


def write_bytes_atomic(path: Path, data: bytes | memoryview, *, durable: bool = True) -> None:
    """Replace ``path`` with ``data`` by a rename. ``durable=False`` skips the two fsyncs:
    the file is still whole or absent, and survives the process, but a machine crash may
    take it back to what it was; for files on a round's critical path whose loss only
    costs work (an fsync behind a checkpoint's 0.4-13 GB of writes waits 0.2-0.5 s here)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        # A full disk fails the write (or the close's flush): the half-written temporary
        # would hold on to the space that is short, and ``path`` is as it was.
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)


def write_json_atomic(path: Path, obj: Any, *, durable: bool = True) -> None:
    write_bytes_atomic(
        path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), durable=durable
    )


def create_secret_once(path: Path, secret: bytes) -> bool:
    """Write ``secret`` at ``path`` (mode 0600) unless a file is there; True when this
    call wrote it. The bytes go to a 0600 temporary first and are linked into place: a
    reader never sees half a key or a world-readable one, and of two processes creating
    it at once both end up reading the one that won the link."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        try:
            os.fchmod(fd, 0o600)  # an existing temporary of a dead process kept its mode
            os.write(fd, secret)
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        fsync_dir(path.parent)
        return True
    finally:
        tmp.unlink(missing_ok=True)
