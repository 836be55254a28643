"""A scope bigger than one framework message, carried in parts (issue 30, item 2).

Flower caps a message at 2 GiB, and a message of NVFlare or Flower is held whole in memory
at least once on each side: a round's broadcast in one task, or a site's upload in one
reply, would cap the scope and make the driver hold a whole scope per site. So both travel
in windows of at most a message budget (``DVLA_PUSH_MESSAGE_BYTES``, else sized from the
sites under a simulation, :func:`sized_budget`, and :data:`DEFAULT_MESSAGE_BYTES` under a
deployment): a window holds whole protocol messages (a chunk is never cut)
and at least one of them, so a window can pass the budget by one chunk at most.

Down: the driver cuts the broadcast into windows with the download's own ``start_seq``
(each window is a fresh read of the broadcast file the server keeps); every window but the
last travels in a ``part`` task that the site spools to its state directory and acks; the
last one rides in the round's ``work`` task, which names how many parts came before.
Up: the site's upload stream stays in memory while it fits the budget; past it, the stream
is spooled and the reply carries its first window and the offset of the next; the driver
pulls the rest with ``pull`` tasks while it feeds the API's upload, so it holds one window
of a site at a time. A scope within the budget takes one task each way, as before.

Spooled parts are files, not process memory, because Flower's deployment starts a
ClientApp process per message.
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from dvla.common.link_sizing import upload_window_for

# Well below Flower's 2 GiB cap. A scope up to ~130 M parameters in bf16 still takes one
# task each way. Under a deployment runtime each message costs the framework a round of
# its own protocol (under Flower's, a ClientApp process), so the windows stay this large.
DEFAULT_MESSAGE_BYTES = 256 << 20
ENV = "DVLA_PUSH_MESSAGE_BYTES"
MAX_MESSAGE_BYTES = (2 << 30) - (64 << 20)  # Flower's cap, less a margin for framing
# Under a simulation the framework's engine runs in the server's process and holds several
# copies of every site's window at once (Flower 1.42 at 1.1 B parameters, 2 sites: master
# + 3.3 GB with 256 MiB windows, + 0.79-0.95 GB with 64 MiB: about six windows a site;
# bench/results/big_scope.md), while the round takes as long either way (76.1 s against
# 75.5 s). So there the windows are sized so that the copies of every site's fit
# ``SIMULATION_WINDOWS_BYTES``, leaving the rest of the bound (master + 1 GB) to the
# server's own buffers: 2 sites get 64 MiB, 8 sites 16 MiB, from 32 sites on 4 MiB.
SIMULATION_WINDOWS_BYTES = 768 << 20
WINDOW_COPIES = 6
MIN_SIZED_MESSAGE_BYTES = 4 << 20  # a window holds one whole chunk at least, whatever this

_LEN = struct.Struct("<Q")
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
DIR = "push-parts"  # in the site's state directory


def message_budget(
    value: str | int | None = None, *, sites: int = 1, simulation: bool = False
) -> int:
    """The bytes a message may carry: ``value``, else ``DVLA_PUSH_MESSAGE_BYTES``, else the
    default: ``sized_budget(sites)`` under a simulation, :data:`DEFAULT_MESSAGE_BYTES`
    under a deployment. ValueError saying the valid range."""
    raw = os.environ.get(ENV) if value is None else value
    if raw is None or raw == "":
        return sized_budget(sites) if simulation else DEFAULT_MESSAGE_BYTES
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"{ENV}={raw!r} is not a byte count; give an integer") from None
    if not 1 <= n <= MAX_MESSAGE_BYTES:
        raise ValueError(
            f"message budget {n} bytes is out of range; valid: 1..{MAX_MESSAGE_BYTES} "
            "(Flower caps a message at 2 GiB)"
        )
    return n


def sized_budget(sites: int) -> int:
    """A simulation's message budget for ``sites`` sites: the largest power of two whose
    ``WINDOW_COPIES`` copies for every site fit ``SIMULATION_WINDOWS_BYTES`` (sized as the
    server's upload windows are, common/link_sizing.py), within
    ``MIN_SIZED_MESSAGE_BYTES``..``DEFAULT_MESSAGE_BYTES`` (1 site: 128 MiB; 2: 64 MiB;
    8: 16 MiB; 32 or more: 4 MiB)."""
    return upload_window_for(
        sites,
        SIMULATION_WINDOWS_BYTES // WINDOW_COPIES,
        MIN_SIZED_MESSAGE_BYTES,
        DEFAULT_MESSAGE_BYTES,
    )


def check_id(value: bytes, what: str) -> str:
    """A part id from a task: a file name component, so restricted; ValueError else."""
    text = value.decode("ascii", "replace")
    if not _ID.match(text):
        raise ValueError(f"{what} {text[:80]!r} is not valid; valid: 1-64 of [A-Za-z0-9_-]")
    return text


def write(path: Path, messages: Iterable[bytes]) -> int:
    """Write ``messages`` length-prefixed to ``path`` (replaced); the bytes written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    n = 0
    with open(tmp, "wb") as f:
        for m in messages:
            f.write(_LEN.pack(len(m)))
            f.write(m)
            n += _LEN.size + len(m)
    os.replace(tmp, path)
    return n


def _length(f: BinaryIO, path: Path, pos: int) -> int | None:
    """The length of the message whose prefix starts at byte ``pos``; None at the end."""
    head = f.read(_LEN.size)
    if not head:
        return None
    if len(head) != _LEN.size:
        raise ValueError(f"{path.name} is cut short at byte {pos}")
    n: int = _LEN.unpack(head)[0]
    return n


def _body(f: BinaryIO, path: Path, pos: int, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ValueError(f"{path.name} is cut short in a message at byte {pos}")
    return data


def read(path: Path, offset: int = 0, budget: int | None = None) -> tuple[list[bytes], int | None]:
    """The messages of ``path`` from byte ``offset``: all of them, or a window of at most
    ``budget`` bytes (at least one message); and the offset of the next, None at the end."""
    out: list[bytes] = []
    size = 0
    with open(path, "rb") as f:
        f.seek(offset)
        pos = offset
        while (n := _length(f, path, pos)) is not None:
            if out and budget is not None and size + n > budget:
                return out, pos
            out.append(_body(f, path, pos, n))
            size += n
            pos += _LEN.size + n
    return out, None


def iterate(paths: Iterable[Path]) -> Iterator[bytes]:
    """Every message of ``paths`` in order, one message in memory at a time."""
    for path in paths:
        with open(path, "rb") as f:
            pos = 0
            while (n := _length(f, path, pos)) is not None:
                yield _body(f, path, pos, n)
                pos += _LEN.size + n


def download_part(state_dir: Path, ident: str, part: int) -> Path:
    return state_dir / DIR / f"down-{ident}-{part:05d}"


def upload_spool(state_dir: Path, ident: str) -> Path:
    return state_dir / DIR / f"up-{ident}"


def clear(state_dir: Path, prefix: str, keep: str | None = None) -> None:
    """Remove the spooled parts named ``prefix*`` but those of ``keep``'s id."""
    d = state_dir / DIR
    if not d.is_dir():
        return
    for p in d.iterdir():
        if p.name.startswith(prefix) and (keep is None or not p.name.startswith(keep)):
            p.unlink(missing_ok=True)
