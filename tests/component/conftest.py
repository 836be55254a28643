"""An in-process aggregation server on 127.0.0.1:0 and a wire-level test site."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from dvla.client.scope_stream import ScopeStream
from dvla.client.transfer import upload_messages
from dvla.common.chunkwire import add_federation_servicer, federation_stub
from dvla.common.codec import StreamFormat, stream_digest
from dvla.common.config import parse_config
from dvla.common.partition import PartitionManifest
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest, TensorSpec, f32_to_bf16_bits
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, DTYPE_TO_PB, SERVER_OPTIONS, shard_to_pb
from dvla.server.coordinator import Coordinator
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.scope import ExpectedScope
from dvla.server.servicer import FederationServicer
from dvla.v1 import federation_pb2 as pb
from dvla.v1 import federation_pb2_grpc as pb_grpc

SHAPES = [[128, 64], [64]]


def base_config(**fl: object) -> dict:  # type: ignore[type-arg]
    return {
        "name": "component",
        "backend": {"name": "numpy", "shapes": SHAPES},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": 3, "local_steps": 1, **fl},
        "transfer": {"chunk_size_bytes": 4096, "compression": "zstd"},
        "server": {"done_grace_s": 0},
    }


@dataclass
class Server:
    fed: Federation
    stub: pb_grpc.FederationStub
    registry: CollectorRegistry
    thread: threading.Thread
    address: str = ""

    def rejected(self, reason: str) -> float:
        v = self.registry.get_sample_value("dvla_server_updates_rejected_total", {"reason": reason})
        return v or 0.0


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator:  # type: ignore[type-arg]
    started: list = []

    def make(
        cfg: dict | None = None,  # type: ignore[type-arg]
        scope: ExpectedScope | None = None,
        partition: PartitionManifest | None = None,
    ) -> Server:
        exp = parse_config(cfg or base_config())
        registry = CollectorRegistry()
        fed = Federation(
            exp,
            tmp_path / f"state{len(started)}",
            ServerMetrics(registry),
            scope=scope or pinned_scope(),
            partition=partition,
        )
        server = grpc.server(ThreadPoolExecutor(16), options=SERVER_OPTIONS)
        servicer = FederationServicer(fed, "test")
        servicer.guard.start()
        add_federation_servicer(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        coord = threading.Thread(target=Coordinator(fed).run, daemon=True)
        coord.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=CLIENT_CHANNEL_OPTIONS)
        s = Server(fed, federation_stub(channel), registry, coord, f"127.0.0.1:{port}")
        started.append((server, fed, channel, servicer.guard))
        return s

    yield make
    for server, fed, channel, guard in started:
        fed.stop()
        channel.close()
        server.stop(0)
        guard.stop()


def manifest() -> Manifest:
    return Manifest.of(TensorSpec(f"t{i:03d}", tuple(s), "float32") for i, s in enumerate(SHAPES))


def manifest_pb(m: Manifest) -> list[pb.TensorSpec]:
    return [
        pb.TensorSpec(name=s.name, shape=list(s.shape), dtype=DTYPE_TO_PB[s.dtype])
        for s in m.tensors
    ]


def initial() -> np.ndarray:
    return np.linspace(-1, 1, manifest().numel, dtype=np.float32)


def pinned_scope() -> ExpectedScope:
    """The scope these tests' experiment pins: their manifest and initial weights."""
    m = manifest()
    return ExpectedScope(
        "pinned", None, m.digest(), len(m), m.numel, stream_digest(initial(), 4096).hex()
    )


class WireSite:
    """A site that speaks the real protocol, and can be told to break it."""

    def __init__(self, server: Server, site_id: str) -> None:
        self.s = server
        self.site_id = site_id
        self.token = ""

    def register(
        self,
        m: Manifest | None = None,
        init: np.ndarray | None = None,
        proximal: bool = True,
        shard: ShardDeclaration | None = None,
        plugins: list[pb.PluginVersion] | None = None,
        feature_stats: bytes = b"",
    ) -> pb.RegisterResponse:
        init = initial() if init is None else init
        req = pb.RegisterRequest(
            site_id=self.site_id,
            software_version="test",
            manifest=manifest_pb(m or manifest()),
            initial_sha256=stream_digest(init, 4096),
            backend="wire",
            supports_proximal=proximal,
            num_train_samples=10,
            plugins=plugins or [],
            feature_stats=feature_stats,
        )
        if shard is not None:
            req.shard.CopyFrom(shard_to_pb(shard))
        resp = self.s.stub.Register(req, timeout=10)
        self.token = resp.session_token
        return resp

    def wait(self, after: int = 0, max_wait: float = 10) -> pb.WaitRoundResponse:
        return self.s.stub.WaitRound(
            pb.WaitRoundRequest(
                site_id=self.site_id,
                session_token=self.token,
                after_round=after,
                max_wait_s=max_wait,
            ),
            timeout=30,
        )

    def messages(
        self,
        raw: bytes,
        *,
        round: int,
        kind: int,
        itemsize: int,
        samples: int = 10,
        episodes: int = 0,
        metrics: dict | None = None,  # type: ignore[type-arg]
        sha: bytes | None = None,
        start_seq: int = 0,
    ) -> list[pb.UploadRequest]:
        fmt = StreamFormat("zstd", 4096, itemsize, len(raw))
        return list(
            upload_messages(
                site_id=self.site_id,
                token=self.token,
                round=round,
                kind="initial" if kind == pb.PAYLOAD_KIND_INITIAL else "delta",
                raw=memoryview(raw),
                sha256=sha or stream_digest(raw, 4096),
                fmt=fmt,
                level=None,
                start_seq=start_seq,
                num_samples=samples,
                num_episodes=episodes,
                metrics=metrics or {"train_loss": 1.0},
                threads=1,
                wire_dtype="float32" if itemsize == 4 else "bfloat16",
            )
        )

    def upload(self, msgs: list[pb.UploadRequest]) -> pb.UploadResponse:
        return self.s.stub.Upload(iter(msgs), timeout=30)

    def upload_initial(self) -> pb.UploadResponse:
        return self.upload(
            self.messages(initial().tobytes(), round=0, kind=pb.PAYLOAD_KIND_INITIAL, itemsize=4)
        )

    def delta_bits(self, value: float = 0.01) -> bytes:
        return f32_to_bf16_bits(np.full(manifest().numel, value, np.float32)).tobytes()

    def upload_delta(self, round: int, value: float = 0.01, **kw: Any) -> pb.UploadResponse:
        return self.upload(
            self.messages(
                self.delta_bits(value), round=round, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2, **kw
            )
        )


def two_sites_in_round(make_server) -> tuple[Server, WireSite, WireSite]:  # type: ignore[no-untyped-def]
    s = make_server()
    a, b = WireSite(s, "site-a"), WireSite(s, "site-b")
    assert a.register().upload_initial
    b.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert a.upload_initial().committed
    assert a.wait().action == pb.ROUND_ACTION_TRAIN
    assert b.wait().action == pb.ROUND_ACTION_TRAIN
    return s, a, b


def site_upload(site: str, token: str, raw: bytes, *, round: int, kind: str) -> Any:
    """The messages of ``raw``'s upload as ``site`` streams it (``kind`` "initial": the
    float32 weights; "delta": a round's bf16 delta), for a test that drives the API."""
    return upload_messages(
        site_id=site,
        token=token,
        round=round,
        kind=kind,
        raw=memoryview(raw),
        sha256=stream_digest(raw, 4096),
        fmt=StreamFormat("zstd", 4096, 4 if kind == "initial" else 2, len(raw)),
        level=None,
        start_seq=0,
        num_samples=10,
        num_episodes=0,
        metrics={"train_loss": 1.0},
        threads=1,
    )


@pytest.fixture
def digests(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """One entry per full pass over a scope (ScopeStream.f32_digest)."""
    calls: list[int] = []
    digest = ScopeStream.f32_digest

    def counted(self: ScopeStream, threads: int = 1) -> bytes:
        calls.append(1)
        return digest(self, threads)

    monkeypatch.setattr(ScopeStream, "f32_digest", counted)
    return calls
