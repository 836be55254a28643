"""How a federation under Flower or NVFlare ended, left in its state directory for the launch.

The server's side of those runtimes runs in a process of the runtime's (a ServerApp, an
NVFlare job), whose exit code the launch never sees: it reads this small JSON file
instead (``done``, ``reason``, ``failed`` when too few sites were left, ``disk_full``
when the state directory was full). That file sits in the state directory, the one a
full disk fills: so the launch *reserves* it before the federation starts (a placeholder
of :data:`RESERVED_BYTES`), and a verdict that cannot be written by a rename (which needs
new space) is written over the placeholder in place, into blocks that are already the
file's. That holds on ext4, xfs and tmpfs; a copy-on-write file system (btrfs, zfs) may
still refuse it, and then the launch finds no verdict (its exit says so).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import structlog

from dvla.common.atomic import write_bytes_atomic, write_json_atomic
from dvla.common.diskfull import disk_full

log = structlog.get_logger("dvla.server")

RESERVED_BYTES = 4096
_PENDING = "pending"  # the placeholder's one key: no verdict yet
_MAX_TEXT = 1000  # characters of one string written in place (the reserve bounds it)


def _padded(record: dict[str, Any]) -> bytes:
    """``record`` as JSON padded with spaces (JSON allows them) to the reserved size; its
    strings shortened to fit."""
    short = {
        k: v if not isinstance(v, str) or len(v) <= _MAX_TEXT else v[: _MAX_TEXT - 3] + "..."
        for k, v in record.items()
    }
    data = (json.dumps(short, sort_keys=True) + "\n").encode()
    if len(data) > RESERVED_BYTES:
        raise ValueError(f"a verdict of {len(data)} bytes does not fit in {RESERVED_BYTES}")
    return data.ljust(RESERVED_BYTES)


def reserve(path: Path) -> None:
    """Replace what ``path`` held (an earlier run's verdict) by a placeholder holding
    the space the verdict will need on a full disk."""
    write_bytes_atomic(path, _padded({_PENDING: True}))


def record(path: Path, verdict: dict[str, Any]) -> bool:
    """Write ``verdict`` to ``path``; on a full disk into its reserved space. False when
    it could not be written (logged): the launch then finds no verdict."""
    try:
        write_json_atomic(path, verdict)
        return True
    except OSError as err:
        if disk_full(err) is None:
            raise
    try:
        data = _padded(verdict)
        with open(path, "r+b") as f:
            if os.fstat(f.fileno()).st_size < len(data):
                raise OSError(f"{path} holds no reserved space (reserve() was not called)")
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except (OSError, ValueError) as err:
        log.error("verdict.unwritable", path=str(path), error=str(err))
        return False
    log.warning("verdict.written_in_place", path=str(path))
    return True


def read(path: Path) -> dict[str, Any] | None:
    """The recorded verdict; None when there is none (missing, the placeholder, or a
    file that does not parse: a write in place cut short)."""
    try:
        value = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    if not isinstance(value, dict) or value.get(_PENDING):
        return None
    return value
