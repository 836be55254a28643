"""Fuzz: the files a crashed process leaves behind and a restarted one reads back (ready
files, checkpoints, upload records and sessions). Garbage in any of them is refused with
the component's own error, or dropped with a warning; it never crashes the reader."""

from __future__ import annotations

import json
from pathlib import Path

from hypothesis import example, given
from hypothesis import strategies as st

from dvla.common.codec import StreamFormat
from dvla.common.readyfile import wait_ready_file
from dvla.server.checkpoint import CheckpointError, CheckpointStore
from dvla.server.uploads import load_records, resume_sessions

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
FILE = st.one_of(st.binary(max_size=300), JSON.map(lambda v: json.dumps(v).encode()))
FMT = StreamFormat("zstd", 4096, 2, 8192)


def _dir(factory, name: str) -> Path:  # type: ignore[no-untyped-def]
    return Path(factory.mktemp(name))


@given(FILE)
@example(b"[1, 2]")
@example(b'"abc"')
def test_ready_files_parse_or_wait(tmp_path_factory, data: bytes) -> None:  # type: ignore[no-untyped-def]
    p = _dir(tmp_path_factory, "ready") / "ready.json"
    p.write_bytes(data)
    try:
        got = wait_ready_file(p, 0.0)
    except TimeoutError:
        return
    assert isinstance(got, dict)


@given(FILE, st.binary(max_size=200))
@example(b'{"manifest": [{"name": "t", "shape": "x", "dtype": "float32"}]}', b"")
@example(b'{"manifest": 1}', b"\x08\x00\x00\x00\x00\x00\x00\x00{}")
def test_checkpoints_load_or_refuse(tmp_path_factory, meta: bytes, master: bytes) -> None:  # type: ignore[no-untyped-def]
    root = _dir(tmp_path_factory, "ckpt")
    d = root / "round-000001"
    d.mkdir()
    (d / "meta.json").write_bytes(meta)
    (d / "master.safetensors").write_bytes(master)
    (d / "strategy.safetensors").write_bytes(master)
    try:
        CheckpointStore(root).load()
    except CheckpointError as err:
        assert "unreadable" in str(err)


@given(FILE, FILE, st.binary(max_size=64))
@example(b'{"path": "../../x", "site_id": "a"}', b"{}", b"")
def test_upload_state_is_dropped_or_resumed(
    tmp_path_factory, record: bytes, meta: bytes, sums: bytes
) -> None:  # type: ignore[no-untyped-def]
    d = _dir(tmp_path_factory, "uploads") / "round-000001"
    d.mkdir()
    (d / "site-a.delta.json").write_bytes(record)
    (d / "site-b.delta.open.json").write_bytes(meta)
    (d / "site-b.delta.sums").write_bytes(sums)
    records = load_records(d, "delta", 4096)
    assert all(r.path.resolve().is_relative_to(d.parent.resolve()) for r in records.values())
    sessions = resume_sessions(d, "delta", FMT, set(records))
    for s in sessions.values():
        s.abort()
