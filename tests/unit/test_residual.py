"""The site's error-feedback residual (client/residual.py) as the site's delta path uses
it (client/site.py ``_delta_chunks`` -> client/scope_stream.py ``coded_delta_chunk`` ->
client/spool.py ``Spool.start``): where each round starts from, what a restart finds, what
a damaged or foreign residual becomes, and that ``decode(code) + residual`` is exactly
what the round had to send."""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from prometheus_client import CollectorRegistry
from structlog.testing import LogCapture

from dvla.client import residual as residual_mod
from dvla.client.backend import TrainPlan
from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.client.metrics import ClientMetrics
from dvla.client.residual import FILES, POINTER, ResidualStore
from dvla.client.scope_stream import ScopeStream
from dvla.client.site import SiteDaemon
from dvla.common.config import ExperimentConfig, parse_config
from dvla.common.delta_codecs import BlockCodec
from dvla.common.streams import scope_format
from dvla.common.tensors import flatten_f32, unflatten

# 10,181 elements: not a whole number of 64- or 256-element blocks, and several 4 KiB
# chunks of every codec below (int8/256: 3 chunks; int4/64: 2; topk/64: 3).
SHAPES = [[100, 97], [33], [7, 64]]
NUMEL = 100 * 97 + 33 + 7 * 64
CHUNK = 4096
CODECS: dict[str, dict[str, Any]] = {
    "int8": {"name": "int8", "block_size": 256},
    "int4": {"name": "int4", "block_size": 64},
    "topk": {"name": "topk", "block_size": 64, "fraction": 0.25},
}


def _exp(codec: dict[str, Any], shapes: list[list[int]] = SHAPES, **extra: Any) -> ExperimentConfig:
    return parse_config(
        {
            "name": "residual",
            "backend": {"name": "numpy", "shapes": shapes, "lr": 0.3},
            "data": {"partitioning": {"num_clients": 2}},
            "fl": {"rounds": 5, "local_steps": 2},
            "transfer": {
                "chunk_size_bytes": CHUNK,
                "compression": "zstd",
                "delta_codec": {**codec, **extra},
            },
        }
    )


def _daemon(exp: ExperimentConfig, state: Path) -> SiteDaemon:
    """A site daemon over the numpy backend (the transport is never used here)."""
    backend = NumpyBackend(exp.backend, site_id="site-1")  # type: ignore[arg-type]
    return SiteDaemon(None, exp, "site-1", backend, state, ClientMetrics(CollectorRegistry()))  # type: ignore[arg-type]


def _train(d: SiteDaemon, round: int) -> None:
    """Train round ``round`` from a global that is a fixed function of the round (as
    every site of a run receives the same global), so a re-run trains the same delta."""
    b = d.backend
    assert isinstance(b, NumpyBackend)
    rng = np.random.default_rng(round)
    glob = rng.standard_normal(NUMEL, dtype=np.float32) * np.float32(0.5)
    b.set_scope(unflatten(d.manifest, glob))
    b.scope_received()
    b.train(TrainPlan(round, d.exp.fl.local_steps))


class Killed(BaseException):
    """The process dying between the residual's record and the delta's meta."""


def _round(d: SiteDaemon, round: int, kill_before_meta: bool = False) -> bytes:
    """Round ``round``'s delta as the site codes and spools it; its spooled bytes."""
    _train(d, round)
    fmt = scope_format(d.exp.transfer, d.manifest, "delta")
    chunk, before_meta = d._delta_chunks(round, fmt)
    hook = before_meta
    if kill_before_meta:
        assert before_meta is not None

        def hook() -> None:
            before_meta()
            raise Killed

    w = d.spool.start(
        round,
        fmt,
        chunk,
        global_sha256="00",
        num_samples=1,
        num_episodes=0,
        metrics={},
        threads=2,
        before_meta=hook,
    )
    if kill_before_meta:
        with pytest.raises(Killed):
            w.wait()
        assert d.spool.get(round) is None  # no meta: a restarted site trains again
        return w.path.read_bytes()
    return w.wait().path.read_bytes()


def _record(state: Path) -> dict[str, Any]:
    rec: dict[str, Any] = json.loads((state / "spool" / POINTER).read_text())
    return rec


def _rounds(state: Path) -> list[int]:
    return [e["round"] for e in _record(state)["entries"]]


def _residual(state: Path, round: int) -> bytes:
    (e,) = [e for e in _record(state)["entries"] if e["round"] == round]
    return (state / "spool" / e["file"]).read_bytes()


@contextlib.contextmanager
def _events(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[MutableMapping[str, Any]]]:
    """client/residual.py's events at every level, whatever structlog was configured to."""
    cap = LogCapture()
    logger = structlog.wrap_logger(
        None, processors=[cap], wrapper_class=structlog.make_filtering_bound_logger(0)
    )
    with monkeypatch.context() as m:
        m.setattr(residual_mod, "log", logger)
        yield cap.entries


def test_the_first_round_starts_from_zero(tmp_path: Path) -> None:
    # Round 1 with error feedback sends what the same codec sends without it.
    with_ef = _round(_daemon(_exp(CODECS["int8"]), tmp_path / "ef"), 1)
    without = _round(_daemon(_exp(CODECS["int8"], error_feedback=False), tmp_path / "no"), 1)
    assert with_ef == without
    assert _rounds(tmp_path / "ef") == [1]


def test_round_r_starts_from_the_newest_residual_before_r(tmp_path: Path) -> None:
    exp = _exp(CODECS["int8"])
    d = _daemon(exp, tmp_path)
    kept = {}
    for r in (1, 2, 3):
        _round(d, r)
        kept[r] = _residual(tmp_path, r)
        assert _rounds(tmp_path) == [r, r - 1][: min(r, 2)]  # this round's, its base
    files = {e["round"]: e["file"] for e in _record(tmp_path)["entries"]}
    assert files[3] != files[2]  # the base is never the file written
    codec = exp.transfer.codec("delta")
    store = ResidualStore(tmp_path / "spool", codec, NUMEL, CHUNK)
    for r, want in ((4, 3), (9, 3), (3, 2)):  # a later round, a skipped one, a re-run
        entry, base = store.base(r)
        assert entry is not None and entry["round"] == want
        assert base is not None and base.tobytes() == kept[want]
    assert store.base(2) == (None, None)  # round 1's residual is no longer on record


def test_the_residual_is_in_what_the_next_round_codes(tmp_path: Path) -> None:
    exp = _exp(CODECS["int8"])
    d = _daemon(exp, tmp_path / "ef")
    _round(d, 1)
    on_residual = _round(d, 2)
    # The same round 2 on a site with no residual (error feedback off) codes other bytes.
    off = _daemon(_exp(CODECS["int8"], error_feedback=False), tmp_path / "off")
    assert _round(off, 2) != on_residual


def test_a_round_rerun_after_a_kill_before_its_meta_writes_the_same_bytes(
    tmp_path: Path,
) -> None:
    exp = _exp(CODECS["int8"])
    clean = _daemon(exp, tmp_path / "clean")
    want, want_res = [], []
    for r in (1, 2, 3):
        want.append(_round(clean, r))
        want_res.append(_residual(tmp_path / "clean", r))

    state = tmp_path / "killed"
    d = _daemon(exp, state)
    assert _round(d, 1) == want[0]
    first = _round(d, 2, kill_before_meta=True)
    assert first == want[1] and _rounds(state) == [2, 1]  # round 2's residual is on record
    killed = _record(state)
    assert _residual(state, 2) == want_res[1]
    # The restarted site (a new daemon on the same state dir) trains round 2 again.
    d2 = _daemon(exp, state)
    entry, _ = ResidualStore(state / "spool", exp.transfer.codec("delta"), NUMEL, CHUNK).base(2)
    assert entry is not None and entry["round"] == 1  # the base the first attempt took
    assert _round(d2, 2) == want[1]
    # The same file rewritten with the same bytes: round 1's, its base, is untouched.
    assert _record(state) == killed and _residual(state, 2) == want_res[1]
    assert _round(d2, 3) == want[2] and _residual(state, 3) == want_res[2]
    assert _record(state) == _record(tmp_path / "clean")


def test_the_digest_is_handed_out_only_once_the_residual_is_on_record(tmp_path: Path) -> None:
    """The upload's trailer carries the stream digest, and the server commits the upload
    on it: were the digest out before the residual's record, a site killed between the
    two would have its delta counted and start the next round from the residual before
    it, sending that one twice and the round's own never."""
    exp = _exp(CODECS["int8"])
    d = _daemon(exp, tmp_path)
    _round(d, 1)
    _train(d, 2)
    fmt = scope_format(exp.transfer, d.manifest, "delta")
    chunk, before_meta = d._delta_chunks(2, fmt)
    assert before_meta is not None
    entered, go = threading.Event(), threading.Event()
    record = before_meta

    def held() -> None:
        entered.set()
        assert go.wait(30)
        record()

    w = d.spool.start(
        2,
        fmt,
        chunk,
        global_sha256="00",
        num_samples=1,
        num_episodes=0,
        metrics={},
        before_meta=held,
    )
    assert entered.wait(30)
    try:
        assert w.digest_now() is None  # every chunk is cast: only the record is missing
        assert _rounds(tmp_path) == [1]
    finally:
        go.set()
    assert w.digest() == bytes.fromhex(w.wait().sha256)
    assert _rounds(tmp_path) == [2, 1]


@pytest.mark.parametrize("damage", ["flipped byte", "cut short", "missing"])
def test_a_damaged_residual_is_dropped_and_the_round_starts_from_zero(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str
) -> None:
    exp = _exp(CODECS["int8"])
    d = _daemon(exp, tmp_path)
    _round(d, 1)
    path = tmp_path / "spool" / _record(tmp_path)["entries"][0]["file"]
    raw = bytearray(path.read_bytes())
    if damage == "flipped byte":
        raw[4 * NUMEL // 2] ^= 0x01
        path.write_bytes(raw)
    elif damage == "cut short":  # a torn write the machine crash kept half of
        path.write_bytes(raw[: len(raw) // 2])
    else:
        path.unlink()
    with _events(monkeypatch) as logs:
        got = _round(d, 2)
    assert [(e["event"], e.get("round")) for e in logs if e["log_level"] == "warning"] == [
        ("residual.lost", 1)
    ]
    assert _rounds(tmp_path) == [2]  # the lost one is no longer on record
    # What round 2 sent is round 2's delta from a zero residual.
    fresh = _daemon(exp, tmp_path / "zero")
    _train(fresh, 2)
    fmt = scope_format(exp.transfer, fresh.manifest, "delta")
    codec = exp.transfer.codec("delta")
    zero = b"".join(
        bytes(fresh.stream.coded_delta_chunk(q, codec, fmt.chunk_size, None, None))
        for q in range(fmt.num_chunks)
    )
    assert got == zero


def test_an_unreadable_record_is_dropped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exp = _exp(CODECS["int8"])
    d = _daemon(exp, tmp_path)
    _round(d, 1)
    (tmp_path / "spool" / POINTER).write_text('{"codec": ')
    with _events(monkeypatch) as logs:
        _round(d, 2)
    assert [e["event"] for e in logs if e["log_level"] == "warning"] == ["residual.lost"]
    assert _rounds(tmp_path) == [2]


@pytest.mark.parametrize(
    ("codec", "shapes"),
    [
        ({"name": "int8", "block_size": 128}, SHAPES),  # another block size
        ({"name": "int4", "block_size": 256}, SHAPES),  # another codec
        ({"name": "int8", "block_size": 256}, [[100, 97], [33]]),  # another scope size
    ],
)
def test_a_residual_of_another_codec_or_scope_is_reset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, codec: dict[str, Any], shapes: list[Any]
) -> None:
    _round(_daemon(_exp(CODECS["int8"]), tmp_path), 1)
    before = _record(tmp_path)
    other = _exp(codec, shapes)
    numel = sum(int(np.prod(s)) for s in shapes)
    store = ResidualStore(tmp_path / "spool", other.transfer.codec("delta"), numel, CHUNK)
    with _events(monkeypatch) as logs:
        assert store.base(2) == (None, None)
    assert [e["event"] for e in logs] == ["residual.reset"]
    assert _record(tmp_path) == before  # nothing is rewritten until a round commits


def test_a_residual_digested_in_another_chunking_is_reset_not_lost(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d = _daemon(_exp(CODECS["int8"]), tmp_path)
    _round(d, 1)
    store = ResidualStore(
        tmp_path / "spool", d.exp.transfer.codec("delta"), d.stream.numel, 2 * CHUNK
    )
    with _events(monkeypatch) as logs:
        assert store.base(2) == (None, None)
    assert [e["event"] for e in logs] == ["residual.reset"]


def test_without_error_feedback_no_residual_is_written(tmp_path: Path) -> None:
    d = _daemon(_exp(CODECS["int8"], error_feedback=False), tmp_path)
    fmt = scope_format(d.exp.transfer, d.manifest, "delta")
    _train(d, 1)
    assert d._delta_chunks(1, fmt)[1] is None  # nothing to record before the meta
    for r in (1, 2):
        _round(d, r)
    names = sorted(p.name for p in (tmp_path / "spool").iterdir())
    assert not {POINTER, *FILES} & set(names), names
    assert d.spool.get(2) is not None


def _records(s: ScopeStream, codec: BlockCodec, chunk: int, r_in: Any, r_out: Any) -> bytes:
    chunks = -(-codec.records(s.numel) // codec.records_per_chunk(chunk))
    return b"".join(bytes(s.coded_delta_chunk(q, codec, chunk, r_in, r_out)) for q in range(chunks))


@pytest.mark.parametrize("name", sorted(CODECS))
def test_decode_plus_new_residual_is_delta_plus_old_residual_bitwise(name: str) -> None:
    exp = _exp(CODECS[name])
    codec = exp.transfer.codec("delta")
    fmt = scope_format(exp.transfer, NumpyBackend(exp.backend, site_id="s").manifest(), "delta")  # type: ignore[arg-type]
    assert NUMEL % codec.block and fmt.num_chunks >= 2  # a partial block, several chunks
    b = NumpyBackend(exp.backend, site_id="site-1")  # type: ignore[arg-type]
    res = b.train(TrainPlan(1, 2))
    assert res.delta is not None
    s = ScopeStream(b.manifest(), b, CHUNK)
    delta = flatten_f32(b.manifest(), dict(res.delta))
    rng = np.random.default_rng(7)
    # An old residual of widely spread magnitudes (some far above the delta, some far
    # below), with exact zeros: every rounding regime of the codes.
    old = (rng.standard_normal(NUMEL) * 10.0 ** rng.uniform(-8, 1, NUMEL)).astype(np.float32)
    old[rng.random(NUMEL) < 0.05] = 0
    for r_in in (None, old):
        new = np.full(NUMEL, np.nan, np.float32)
        records = np.frombuffer(_records(s, codec, fmt.chunk_size, r_in, new), np.uint8)
        assert records.size == codec.stream_bytes(NUMEL) == fmt.total_raw_bytes
        dec = codec.decode(records, np.empty(codec.records(NUMEL) * codec.block, np.float32))
        sent = delta if r_in is None else delta + old  # float32, as the site adds them
        assert sent.dtype == np.float32
        got = dec[:NUMEL] + new
        assert np.array_equal(got.view(np.uint32), sent.view(np.uint32)), name
        assert np.isfinite(new).all()  # every element of the residual was written
        lossy = np.count_nonzero(new)
        assert lossy > NUMEL // 4, lossy  # the code did lose something to keep
