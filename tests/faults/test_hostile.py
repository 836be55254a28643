"""Hostile input against a real dvla-server process while two honest dvla-client processes
federate: a site speaking the real wire protocol breaks it in every way it can; each
request is refused with its own status, message and rejection reason, and the honest
federation ends on the clean run's master."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
import zstandard

from dvla.common.tensors import Manifest, TensorSpec, f32_to_bf16_bits
from dvla.v1 import federation_pb2 as pb
from tests.faults import harness as h
from tests.faults.wire import Experiment, WireSite

pytestmark = pytest.mark.loopback
ROUNDS = 3
C = grpc.StatusCode


@dataclass
class Case:
    name: str
    code: grpc.StatusCode
    reason: str | None  # the rejection metric's label; None: gRPC refuses it itself
    says: str  # part of the status message
    send: Callable[[WireSite, float], object]


def _msgs(w: WireSite, v: float, **kw: object) -> list[pb.UploadRequest]:
    return w.delta_messages(1, v, **kw)


def _chunk(change: Callable[[pb.Chunk], None]) -> Callable[[WireSite, float], object]:
    def send(w: WireSite, v: float) -> object:
        msgs = _msgs(w, v)
        change(msgs[2].chunk)
        return w.upload(msgs)

    return send


def _open(change: Callable[[pb.UploadOpen], None]) -> Callable[[WireSite, float], object]:
    def send(w: WireSite, v: float) -> object:
        msgs = _msgs(w, v)
        change(msgs[0].open)
        return w.upload(msgs)

    return send


def _values(bad: float) -> Callable[[WireSite, float], object]:
    def send(w: WireSite, v: float) -> object:
        x = np.full(w.x.numel, v, np.float32)
        x[12_345] = bad
        return w.upload(
            w.messages(
                f32_to_bf16_bits(x).tobytes(), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2
            )
        )

    return send


def _reorder(msgs: list[pb.UploadRequest], head: list[int]) -> list[pb.UploadRequest]:
    """The messages at ``head`` (indices), then the rest from where head's last one was."""
    return [msgs[i] for i in head] + msgs[max(head) + 1 :]


def _trailer(change: Callable[[pb.StreamTrailer], None]) -> Callable[[WireSite, float], object]:
    def send(w: WireSite, v: float) -> object:
        msgs = _msgs(w, v)
        change(msgs[-1].trailer)
        return w.upload(msgs)

    return send


def _setattr(field: str, value: object) -> Callable[[object], None]:
    return lambda m: setattr(m, field, value)


def _xor_checksum(c: pb.Chunk) -> None:
    c.raw_xxh3_64 ^= 1


def _bomb(c: pb.Chunk) -> None:
    c.frame = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * 10**8)


def _bad_metrics(metrics: dict[str, float]) -> Callable[[WireSite, float], object]:
    return lambda w, v: w.upload(_msgs(w, v, metrics=metrics))


def _wrong_manifest(w: WireSite, v: float) -> object:
    specs = list(w.x.manifest.tensors)
    specs[1] = TensorSpec(specs[1].name, (specs[1].shape[0] + 1,), "float32")
    return w.register(manifest=Manifest.of(specs), site_id="hostile-2")


def _register_shape(shape: tuple[int, ...], site_id: str) -> Callable[[WireSite, float], object]:
    # Manifest() skips the client-side bounds of Manifest.of: what a hostile peer sends.
    def send(w: WireSite, v: float) -> object:
        specs = list(w.x.manifest.tensors)
        specs[0] = TensorSpec(specs[0].name, shape, "float32")
        return w.register(manifest=Manifest(tuple(specs)), site_id=site_id)

    return send


def _register_dup_names(w: WireSite, v: float) -> object:
    specs = list(w.x.manifest.tensors)
    specs[-1] = specs[0]
    return w.register(manifest=Manifest(tuple(specs)), site_id="hostile-6")


def _register_many(w: WireSite, v: float) -> object:
    specs = tuple(TensorSpec(f"t{i:06d}", (1,), "float32") for i in range(200_000))
    return w.register(manifest=Manifest(specs), site_id="hostile-8")


# Issue 13: allocations bounded before they happen, the experiment defining the scope,
# exact and bounded identifiers.
BOUNDS_CASES = [
    Case(
        "chunk claiming a 4 GiB raw length (a ~20-byte message)",
        C.INVALID_ARGUMENT,
        "chunk_span",
        "length 4294967295",
        _chunk(lambda c: (setattr(c, "raw_length_bytes", 2**32 - 1), setattr(c, "frame", b"\0"))),
    ),
    Case(
        "bytes after the chunk's zstd frame",
        C.INVALID_ARGUMENT,
        "bad_frame",
        "followed by other bytes",
        _chunk(lambda c: setattr(c, "frame", c.frame + b"\0" * 8)),
    ),
    Case(
        "register a [1e6, 1e6] tensor (a 4 TB spool before)",
        C.INVALID_ARGUMENT,
        "bad_manifest",
        "holds more than",
        _register_shape((10**6, 10**6), "hostile-4"),
    ),
    Case(
        "register a shape whose size overflows 64 bits",
        C.INVALID_ARGUMENT,
        "bad_manifest",
        "has dimension",
        _register_shape((2**62, 2**62), "hostile-5"),
    ),
    Case(
        "register a manifest that names a tensor twice",
        C.INVALID_ARGUMENT,
        "bad_manifest",
        "twice",
        _register_dup_names,
    ),
    Case(
        "register 200,000 tensors (refused before they are parsed)",
        C.FAILED_PRECONDITION,
        "manifest_mismatch",
        "lists 200000 tensors, the experiment's 3",
        _register_many,
    ),
    Case(
        "site id with a trailing newline",
        C.INVALID_ARGUMENT,
        "bad_site_id",
        "is not valid",
        lambda w, v: w.register(site_id="hostile-7\n"),
    ),
    Case(
        "site id of 100 kB",
        C.INVALID_ARGUMENT,
        "bad_site_id",
        "(100000 characters)",
        lambda w, v: w.register(site_id="h" * 100_000),
    ),
]

CASES = [
    *BOUNDS_CASES,
    Case(
        "stream without an open message",
        C.INVALID_ARGUMENT,
        "malformed",
        "must start with an 'open'",
        lambda w, v: w.upload(_msgs(w, v)[1:]),
    ),
    Case(
        "second open inside a stream",
        C.INVALID_ARGUMENT,
        "malformed",
        "second 'open'",
        lambda w, v: w.upload(_reorder(_msgs(w, v), [0, 1, 2, 0])),
    ),
    Case(
        "chunks out of order",
        C.INVALID_ARGUMENT,
        "chunk_gap",
        "out of order",
        lambda w, v: w.upload(_reorder(_msgs(w, v), [0, 2, 1])),
    ),
    Case(
        "chunk sent twice",
        C.INVALID_ARGUMENT,
        "chunk_duplicate",
        "duplicate",
        lambda w, v: w.upload(_reorder(_msgs(w, v), [0, 1, 2, 2])),
    ),
    Case(
        "chunk at a wrong offset",
        C.INVALID_ARGUMENT,
        "chunk_span",
        "claims offset",
        _chunk(_setattr("raw_offset_bytes", 3)),
    ),
    Case(
        "bad chunk checksum",
        C.DATA_LOSS,
        "bad_checksum",
        "checksum (XXH3-64) mismatch",
        _chunk(_xor_checksum),
    ),
    Case(
        "chunk frame over the size limit",
        C.RESOURCE_EXHAUSTED,
        "chunk_too_large",
        "frame is 2097152 bytes",
        _chunk(_setattr("frame", b"x" * (2 << 20))),
    ),
    Case(
        "message over the 8 MiB bound",
        C.RESOURCE_EXHAUSTED,
        None,
        "Received message larger than max",
        _chunk(_setattr("frame", b"x" * (9 << 20))),
    ),
    Case(
        "zstd bomb (10^8 bytes declared)",
        C.INVALID_ARGUMENT,
        "decompressed_size",
        "declares 100000000 bytes",
        _chunk(_bomb),
    ),
    Case(
        "frame that is not zstd",
        C.INVALID_ARGUMENT,
        "bad_frame",
        "not a zstd frame",
        _chunk(_setattr("frame", b"\x01" * 100)),
    ),
    Case("NaN in the delta", C.INVALID_ARGUMENT, "nonfinite", "NaN or Inf", _values(float("nan"))),
    Case("Inf in the delta", C.INVALID_ARGUMENT, "nonfinite", "NaN or Inf", _values(float("inf"))),
    Case(
        "sample count 0",
        C.INVALID_ARGUMENT,
        "bad_sample_count",
        "num_samples 0 is outside",
        _open(_setattr("num_samples", 0)),
    ),
    # -1 cannot be set on a uint64 field here; a client in another language that casts it
    # sends 2^64-1, which is what the server sees.
    Case(
        "sample count -1 (2^64-1 on the wire)",
        C.INVALID_ARGUMENT,
        "bad_sample_count",
        "num_samples 18446744073709551615 is outside",
        _open(_setattr("num_samples", 2**64 - 1)),
    ),
    Case(
        "sample count 1e18",
        C.INVALID_ARGUMENT,
        "bad_sample_count",
        "num_samples 1000000000000000000 is outside",
        _open(_setattr("num_samples", 10**18)),
    ),
    Case(
        "100 metrics",
        C.INVALID_ARGUMENT,
        "bad_metadata",
        "100 metrics sent; at most 32",
        _bad_metrics({f"m{i}": 1.0 for i in range(100)}),
    ),
    Case(
        "metric name of 10 kB",
        C.INVALID_ARGUMENT,
        "bad_metadata",
        "is not 1-64 characters",
        _bad_metrics({"x" * 10_000: 1.0}),
    ),
    Case(
        "NaN metric value",
        C.INVALID_ARGUMENT,
        "bad_metadata",
        "metrics must be finite",
        _bad_metrics({"train_loss": float("nan")}),
    ),
    Case(
        "64 kB of gRPC request metadata",
        C.RESOURCE_EXHAUSTED,
        None,
        "metadata size exceeds",
        lambda w, v: w.upload(_msgs(w, v), metadata=[("x-pad", "a" * 65536)]),
    ),
    Case(
        "upload of the wrong size",
        C.INVALID_ARGUMENT,
        "size_mismatch",
        "the scope is",
        lambda w, v: w.upload(
            w.messages(w.delta_bits(v)[:-2], round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
        ),
    ),
    Case(
        "trailer digest not the stream's",
        C.DATA_LOSS,
        "bad_digest",
        "does not match its trailer",
        _trailer(lambda t: setattr(t, "sha256", b"\0" * 32)),
    ),
    Case(
        "trailer with a wrong chunk count",
        C.INVALID_ARGUMENT,
        "trailer_mismatch",
        "trailer says",
        _trailer(lambda t: setattr(t, "num_chunks", 7)),
    ),
    Case(
        "forged session token",
        C.UNAUTHENTICATED,
        "unknown_session",
        "no live session",
        _open(_setattr("session_token", "forged")),
    ),
    Case(
        "register with a different manifest",
        C.FAILED_PRECONDITION,
        "manifest_mismatch",
        "'t001' shape [512]",
        _wrong_manifest,
    ),
    Case(
        "register with other initial weights",
        C.FAILED_PRECONDITION,
        "initial_mismatch",
        "different initial weights",
        lambda w, v: w.register(init_sha=b"\1" * 32, site_id="hostile-3"),
    ),
]


def test_hostile_requests_are_refused_while_honest_sites_federate(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row(f"hostile wire input ({len(CASES)} kinds), real server")
    # Quorum 2 of 3: the hostile site is sampled for round 1 but never commits, and the
    # round closes with the honest two once its lease runs out.
    cfg = h.config(tmp_path, ROUNDS, num_clients=3, fl={"min_sites": 2}, server={"lease_s": 2.0})
    lab = h.Lab(tmp_path, procs, cfg)
    results: list[tuple[Case, grpc.StatusCode | None, str]] = []
    try:
        lab.start_server()
        w = WireSite(lab.address, "hostile", Experiment(cfg))
        assert w.register().upload_initial  # first in: it seeds the global model
        alive = threading.Event()

        def keepalive() -> None:
            while not alive.wait(0.3):
                w.heartbeat(0)

        t = threading.Thread(target=keepalive, daemon=True)
        t.start()
        sites = [lab.start_site("site-0"), lab.start_site("site-1")]
        h.wait_for(
            lambda: lab.metrics()["dvla_server_active_sites"] == 3,
            60,
            "three registered sites",
            procs,
        )
        assert w.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
        assert w.upload_initial().committed  # the true initial scope: honest on this one
        plan = w.wait(max_wait=30)
        assert plan.action == pb.ROUND_ACTION_TRAIN and plan.plan.round == 1
        with pytest.raises(ValueError, match="out of range"):
            pb.UploadOpen(num_samples=-1)
        for i, case in enumerate(CASES):
            try:
                case.send(w, 0.001 * (i + 1))  # a new update each time: a new session
                results.append((case, None, "accepted"))
            except grpc.RpcError as err:
                results.append((case, err.code(), err.details() or ""))
        metrics = lab.metrics()
        alive.set()
        t.join(timeout=10)
        row.injected = len(CASES)
        h.finish([*sites, lab.server])
    finally:
        lab.close()

    wrong = [
        (c.name, code, msg[:200]) for c, code, msg in results if code != c.code or c.says not in msg
    ]
    assert not wrong, wrong
    for reason in {c.reason for c in CASES if c.reason}:
        want = sum(1 for c in CASES if c.reason == reason)
        got = metrics.get(f'dvla_server_updates_rejected_total{{reason="{reason}"}}', 0)
        assert got == want, (reason, got, want)
    assert h.membership(lab.state) == [["site-0", "site-1"]] * ROUNDS
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "-"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    counted = sum(1 for c in CASES if c.reason)
    fault_report.figure(
        f"hostile input: {len(CASES)} kinds refused with their own status; "
        f"{counted} counted in dvla_server_updates_rejected_total by reason, "
        f"{len(CASES) - counted} refused by gRPC's own limits first"
    )
    row.survived = True
