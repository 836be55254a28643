"""The site's transfers as pipelines: a download casts into the backend on its own stage,
in order, each chunk's buffer untouched until the sink is done with it; a delta is read
for its upload while it is still being cast and spooled, and its digest closes the
stream."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dvla.client.spool import Spool
from dvla.client.transfer import GlobalDownload, upload_messages
from dvla.common.codec import StreamFormat, stream_digest
from tests.unit.test_download_spool import FMT, RAW, SHA, Stub

DELTA = StreamFormat("none", 4096, 2, 5 * 4096 + 1000)
BITS = np.random.default_rng(1).integers(0, 1 << 16, DELTA.total_raw_bytes // 2, np.uint16)


class SlowSink:
    """Copies each chunk after a pause: a buffer reused too early would show."""

    def __init__(self) -> None:
        self.buf = bytearray(FMT.total_raw_bytes)
        self.offsets: list[int] = []
        self.threads: set[str] = set()

    def __call__(self, raw_offset: int, raw: memoryview | bytes) -> None:
        self.threads.add(threading.current_thread().name)
        time.sleep(0.02)
        self.buf[raw_offset : raw_offset + len(raw)] = raw
        self.offsets.append(raw_offset)


def test_a_download_casts_on_its_own_stage_in_order() -> None:
    sink = SlowSink()
    GlobalDownload(3, SHA, sink, None, FMT).run(Stub(), "s", "t")  # type: ignore[arg-type]
    assert bytes(sink.buf) == RAW
    assert sink.offsets == [FMT.chunk_span(q)[0] for q in range(FMT.num_chunks)]
    assert sink.threads == {"dvla-cast"}


def test_a_sink_error_ends_the_download() -> None:
    def sink(raw_offset: int, raw: memoryview | bytes) -> None:
        if raw_offset:
            raise OSError("the backend's device is gone")

    with pytest.raises(OSError, match="device is gone"):
        GlobalDownload(3, SHA, sink, None, FMT).run(Stub(), "s", "t")  # type: ignore[arg-type]


def _chunk(gate: threading.Event | None = None, fail_at: int | None = None):  # type: ignore[no-untyped-def]
    raw = memoryview(BITS).cast("B")

    def chunk(seq: int) -> memoryview:
        if seq >= 2 and gate is not None:
            gate.wait(10)
        if seq == fail_at:
            raise ValueError(f"chunk {seq} cannot be cast")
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
    w.wait()  # type: ignore[attr-defined]  # the meta follows the digest
    again = Spool(tmp_path, DELTA.chunk_size).get(1)
    assert again is not None and again.sha256 == want.hex() and again.num_samples == 3


def test_an_upload_takes_the_chunks_just_cast_from_memory_and_older_ones_from_the_spool(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cast ran ahead of the upload: the first RECENT_CHUNKS chunks it has not read
    are the cast bytes themselves, the rest are read back from the spool file; either way
    the bytes are the delta's."""
    import dvla.client.spool as spool_mod

    from_file: list[int] = []
    real = spool_mod._read_chunk

    def counted(path: Path, fmt: StreamFormat, seq: int) -> bytes:
        from_file.append(seq)
        return real(path, fmt, seq)

    monkeypatch.setattr(spool_mod, "_read_chunk", counted)
    w = _start(tmp_path, _chunk(None))
    w.wait()  # type: ignore[attr-defined]
    got = b"".join(w.read_chunk(DELTA, q) for q in range(DELTA.num_chunks))  # type: ignore[attr-defined]
    assert got == BITS.tobytes()
    assert from_file == list(range(spool_mod.RECENT_CHUNKS, DELTA.num_chunks))
    assert w.read_chunk(DELTA, 0) == BITS.tobytes()[:4096]  # type: ignore[attr-defined]
    assert from_file[-1] == 0  # a retry from chunk 0 reads the spool


def test_a_cast_error_reaches_the_reader(tmp_path: Path) -> None:
    gate = threading.Event()  # chunk 3 fails only once chunk 0 was read (no race)
    w = _start(tmp_path, _chunk(gate, fail_at=3))
    assert w.read_chunk(DELTA, 0)  # type: ignore[attr-defined]
    gate.set()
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
