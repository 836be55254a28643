"""The site's transfers as pipelines: a delta is read for its upload while it is still
being cast and spooled, and its digest closes the stream."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from dvla.client.spool import Spool
from dvla.client.transfer import upload_messages
from dvla.common.codec import StreamFormat, stream_digest

DELTA = StreamFormat("none", 4096, 2, 5 * 4096 + 1000)
BITS = np.random.default_rng(1).integers(0, 1 << 16, DELTA.total_raw_bytes // 2, np.uint16)


def _chunk(gate: threading.Event | None = None, fail_at: int | None = None):  # type: ignore[no-untyped-def]
    raw = memoryview(BITS).cast("B")

    def chunk(seq: int) -> memoryview:
        if seq == fail_at:
            raise ValueError(f"chunk {seq} cannot be cast")
        if seq >= 2 and gate is not None:
            gate.wait(10)
        off, length = DELTA.chunk_span(seq)
        return raw[off : off + length]

    return chunk


def _start(tmp: Path, chunk) -> object:  # type: ignore[no-untyped-def]
    return Spool(tmp, DELTA.chunk_size).start(
        1, DELTA, chunk, global_sha256="ab", num_samples=3, num_episodes=1, metrics={}, threads=1
    )


def test_a_delta_is_read_while_it_is_cast_and_its_meta_comes_last(tmp_path: Path) -> None:
    gate = threading.Event()
    w = _start(tmp_path, _chunk(gate))
    assert w.read_chunk(DELTA, 1) == BITS.tobytes()[4096:8192]  # type: ignore[attr-defined]
    assert w.digest_now() is None  # type: ignore[attr-defined]
    assert Spool(tmp_path, DELTA.chunk_size).get(1) is None  # no meta: a restart retrains
    gate.set()
    got = b"".join(w.read_chunk(DELTA, q) for q in range(DELTA.num_chunks))  # type: ignore[attr-defined]
    assert got == BITS.tobytes()
    want = stream_digest(BITS, DELTA.chunk_size)
    assert w.digest() == want  # type: ignore[attr-defined]
    again = Spool(tmp_path, DELTA.chunk_size).get(1)
    assert again is not None and again.sha256 == want.hex() and again.num_samples == 3


def test_a_cast_error_reaches_the_reader(tmp_path: Path) -> None:
    w = _start(tmp_path, _chunk(fail_at=3))
    assert w.read_chunk(DELTA, 0)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="chunk 3 cannot be cast"):
        w.read_chunk(DELTA, 4)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="chunk 3"):
        w.digest()  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="chunk 3"):  # what the site raises, not gRPC's
        w.raise_failure()  # type: ignore[attr-defined]
    w.join()  # type: ignore[attr-defined]


def test_an_upload_whose_digest_comes_last_opens_without_one() -> None:
    want = stream_digest(BITS, DELTA.chunk_size)
    asked: list[int] = []

    def digest() -> bytes:
        asked.append(len(asked))
        return want

    msgs = list(
        upload_messages(
            site_id="s",
            token="t",
            round=1,
            kind="delta",
            raw=memoryview(BITS).cast("B"),
            sha256=digest,
            fmt=DELTA,
            level=None,
            start_seq=0,
            num_samples=1,
            num_episodes=0,
            metrics={},
            threads=1,
        )
    )
    assert msgs[0].open.stream.sha256 == b""  # type: ignore[union-attr]
    assert msgs[-1].trailer.sha256 == want and asked == [0]  # type: ignore[union-attr]
