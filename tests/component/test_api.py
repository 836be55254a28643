"""The service without a network: FederationAPI (server/api.py) driven with plain Callers.

No gRPC here: each request goes straight to the API with a Caller, each refusal comes
back as the FederationError (code, stable reason) the servicer answers with, counted."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from dvla.common.chunkwire import decode_download_response
from dvla.common.codec import StreamVerifier, stream_digest
from dvla.common.config import parse_config
from dvla.common.tensors import f32_to_bf16_bits
from dvla.common.wire import format_from_pb
from dvla.server.api import FederationAPI
from dvla.server.caller import Caller, LocalCall
from dvla.server.coordinator import Coordinator
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.sites import FederationError
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import (
    base_config,
    initial,
    manifest,
    manifest_pb,
    pinned_scope,
    site_upload,
)


@dataclass
class Service:
    api: FederationAPI
    fed: Federation
    registry: CollectorRegistry

    def rejected(self, reason: str) -> float:
        v = self.registry.get_sample_value("dvla_server_updates_rejected_total", {"reason": reason})
        return v or 0.0


@pytest.fixture
def make_service(tmp_path: Path) -> Iterator[Any]:
    made: list[tuple[Federation, threading.Thread]] = []

    def make(require_identity: bool = False) -> Service:
        registry = CollectorRegistry()
        fed = Federation(
            parse_config(base_config()),
            tmp_path / f"state{len(made)}",
            ServerMetrics(registry),
            scope=pinned_scope(),
        )
        coord = threading.Thread(target=Coordinator(fed).run, daemon=True)
        coord.start()
        made.append((fed, coord))
        return Service(FederationAPI(fed, "test", require_identity=require_identity), fed, registry)

    yield make
    for fed, coord in made:
        fed.stop()
        coord.join(30)


def _caller(site: str, **kw: Any) -> Caller:
    return Caller(f"test:{site}", **kw)


def _register(svc: Service, site: str) -> pb.RegisterResponse:
    req = pb.RegisterRequest(
        site_id=site,
        software_version="test",
        manifest=manifest_pb(manifest()),
        initial_sha256=stream_digest(initial(), 4096),
        backend="plain",
        supports_proximal=True,
        num_train_samples=10,
    )
    return svc.api.register(req, _caller(site))


def _wait(svc: Service, site: str, token: str, after: int = 0) -> pb.WaitRoundResponse:
    req = pb.WaitRoundRequest(site_id=site, session_token=token, after_round=after, max_wait_s=10)
    return svc.api.wait_round(req, _caller(site))


def _upload(svc: Service, site: str, token: str, raw: bytes, *, round: int, kind: str) -> Any:
    msgs = site_upload(site, token, raw, round=round, kind=kind)
    return svc.api.upload(msgs, _caller(site))


def test_an_unknown_session_is_refused_with_its_code_and_reason(make_service) -> None:  # type: ignore[no-untyped-def]
    svc = make_service()
    _register(svc, "site-a")
    with pytest.raises(FederationError) as err:
        _wait(svc, "site-a", "forged")
    assert (err.value.code, err.value.reason) == ("UNAUTHENTICATED", "unknown_session")
    assert "register again" in str(err.value)
    assert svc.rejected("unknown_session") == 1


def test_with_identities_required_a_caller_acts_only_as_its_own_site(make_service) -> None:  # type: ignore[no-untyped-def]
    svc = make_service(require_identity=True)
    req = pb.GetExperimentRequest(site_id="site-a")
    for who in (None, "site-b"):
        with pytest.raises(FederationError) as err:
            svc.api.get_experiment(req, _caller("site-a", identity=who))
        assert (err.value.code, err.value.reason) == ("PERMISSION_DENIED", "identity_mismatch")
    assert svc.rejected("identity_mismatch") == 2
    got = svc.api.get_experiment(req, _caller("site-a", identity="site-a"))
    assert got.experiment == "component" and got.config_sha256


def test_an_admitted_upload_and_the_round_s_download(make_service) -> None:  # type: ignore[no-untyped-def]
    svc = make_service()
    a, b = _register(svc, "site-a"), _register(svc, "site-b")
    assert a.upload_initial and not b.upload_initial
    assert _wait(svc, "site-a", a.session_token).action == pb.ROUND_ACTION_UPLOAD_INITIAL
    up = _upload(svc, "site-a", a.session_token, initial().tobytes(), round=0, kind="initial")
    assert up.committed and not up.duplicate
    plan = _wait(svc, "site-b", b.session_token)
    assert plan.action == pb.ROUND_ACTION_TRAIN and plan.plan.round == 1

    # The round's broadcast: a header, every chunk, a trailer whose digest the chunks match.
    req = pb.DownloadRequest(site_id="site-b", session_token=b.session_token, round=1)
    call = LocalCall()
    msgs = [
        decode_download_response(m.SerializeToString())
        for m in svc.api.download(req, _caller("site-b", call=call))
    ]
    call.end()
    header, chunks, trailer = msgs[0].header, msgs[1:-1], msgs[-1].trailer
    fmt, wire_dtype = format_from_pb(header)
    assert wire_dtype == "bfloat16" and len(chunks) == fmt.num_chunks == trailer.num_chunks
    verifier = StreamVerifier(fmt)
    raw = b"".join(
        bytes(
            verifier.accept(c.seq, c.raw_offset_bytes, c.raw_length_bytes, c.frame, c.raw_xxh3_64)
        )
        for c in (m.chunk for m in chunks)
    )
    verifier.finish(trailer.num_chunks, trailer.total_raw_bytes, trailer.sha256)
    assert raw == f32_to_bf16_bits(initial()).tobytes()
    assert svc.api.guard.open_streams == 0  # each stream gave its place back

    # Resuming past the stream's end is refused, counted, and holds no stream either.
    past = pb.DownloadRequest(
        site_id="site-b", session_token=b.session_token, round=1, start_seq=fmt.num_chunks + 1
    )
    with pytest.raises(FederationError) as err:
        list(svc.api.download(past, _caller("site-b")))
    assert (err.value.code, err.value.reason) == ("OUT_OF_RANGE", "bad_resume")
    assert svc.rejected("bad_resume") == 1 and svc.api.guard.open_streams == 0

    delta = f32_to_bf16_bits(np.full(manifest().numel, 0.01, np.float32)).tobytes()
    assert _upload(svc, "site-b", b.session_token, delta, round=1, kind="delta").committed
    assert svc.fed.uploaded(1) == {"site-b"}
    again = _upload(svc, "site-b", b.session_token, delta, round=1, kind="delta")
    assert again.committed and again.duplicate  # a replay is acknowledged, counted once
