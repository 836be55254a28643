"""Tasks: the federation protocol's messages, bundled for runtimes that push work to sites.

Flower and NVFlare do not let a site call the server: the server sends a site a task and
waits for its reply. Under them the server's driver (``runtimes/push/server.py``) makes the calls a
gRPC site would make on its behalf and ships the messages the site needs (its session, the
round plan, the broadcast's chunks) in a task; the site (``runtimes/push/site.py``) answers
with the messages it would have sent (its registration, or its upload stream). A scope
bigger than the message budget goes in parts each way (``runtimes/push/parts.py``). Every
message is the protocol's own serialized bytes, so the bf16 delta a site sends under Flower
is byte for byte the one it sends over gRPC.

A task or a reply is a flat mapping of names to bytes or lists of bytes (what Flower's
``ConfigRecord`` holds); :func:`pack` and :func:`unpack` make one bytes object of it for
runtimes that carry a single blob (NVFlare), checking every length against the input.
"""

from __future__ import annotations

import struct

Task = dict[str, bytes | list[bytes]]

# Task kinds (the "kind" entry).
JOIN = b"join"  # -> reply "register": RegisterRequest
WORK = b"work"  # "session", "wait" (+ "download") -> reply "upload": UploadRequest stream
# Entries of a split scope (runtimes/push/parts.py):
# - a WORK task's "budget" (U64): the bytes a reply may carry; "download-id" and "parts"
#   (U64): the broadcast's earlier windows came in that many PART tasks of that id.
# - a reply's "upload-id" and "offset" (U64): the upload goes on; PULL for the next window.
PART = b"part"  # "download-id", "part" (U64), "download" -> reply "part": the same number
PULL = b"pull"  # "upload-id", "offset", "budget" -> reply "upload" (+ "offset" if more)

_MAGIC = b"DVT1"
_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
MAX_ENTRIES = 64
MAX_ITEMS = 1 << 20


def pack(task: Task) -> bytes:
    out = [_MAGIC, _U32.pack(len(task))]
    for key, value in task.items():
        k = key.encode()
        out += [_U16.pack(len(k)), k]
        if isinstance(value, bytes | bytearray | memoryview):
            out += [_U8.pack(0), _U64.pack(len(value)), bytes(value)]
        else:
            out += [_U8.pack(1), _U32.pack(len(value))]
            for item in value:
                out += [_U64.pack(len(item)), bytes(item)]
    return b"".join(out)


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.mv = memoryview(data)
        self.pos = 0

    def take(self, n: int, what: str) -> memoryview:
        if n > len(self.mv) - self.pos:
            raise ValueError(
                f"task blob is truncated: {what} needs {n} bytes at offset {self.pos}, "
                f"{len(self.mv) - self.pos} remain"
            )
        out = self.mv[self.pos : self.pos + n]
        self.pos += n
        return out

    def num(self, s: struct.Struct, what: str) -> int:
        value: int = s.unpack(self.take(s.size, what))[0]
        return value


def unpack(data: bytes) -> Task:
    """The task in ``data``; ValueError saying what is wrong with a malformed one."""
    r = _Reader(data)
    if bytes(r.take(4, "the magic")) != _MAGIC:
        raise ValueError("not a decent-vla task blob (bad magic)")
    n = r.num(_U32, "the entry count")
    if n > MAX_ENTRIES:
        raise ValueError(f"task blob claims {n} entries; at most {MAX_ENTRIES} are valid")
    task: Task = {}
    for _ in range(n):
        key = bytes(r.take(r.num(_U16, "a key length"), "a key")).decode("utf-8", "replace")
        kind = r.num(_U8, "a value type")
        if kind == 0:
            task[key] = bytes(r.take(r.num(_U64, "a value length"), f"value {key!r}"))
        elif kind == 1:
            count = r.num(_U32, "a list length")
            if count > MAX_ITEMS:
                raise ValueError(f"task entry {key!r} claims {count} items; at most {MAX_ITEMS}")
            task[key] = [
                bytes(r.take(r.num(_U64, "an item length"), f"an item of {key!r}"))
                for _ in range(count)
            ]
        else:
            raise ValueError(f"task entry {key!r} has value type {kind}; 0 or 1 are valid")
    if r.pos != len(r.mv):
        raise ValueError(f"task blob has {len(r.mv) - r.pos} bytes after its last entry")
    return task


def one(task: Task, key: str) -> bytes:
    """Entry ``key`` as bytes; ValueError naming what the task lacks."""
    value = task.get(key)
    if not isinstance(value, bytes):
        raise ValueError(f"task lacks its {key!r} entry (bytes); it has {sorted(task)}")
    return value


def many(task: Task, key: str) -> list[bytes]:
    value = task.get(key, [])
    if not isinstance(value, list):
        raise ValueError(f"task entry {key!r} must be a list of messages")
    return value


def num(value: int) -> bytes:
    """An integer entry (U64)."""
    return _U64.pack(value)


def number(task: Task, key: str) -> int:
    """Integer entry ``key``; ValueError naming what the task lacks or holds instead."""
    data = one(task, key)
    if len(data) != _U64.size:
        raise ValueError(f"task entry {key!r} must be a U64 ({_U64.size} bytes); got {len(data)}")
    value: int = _U64.unpack(data)[0]
    return value
