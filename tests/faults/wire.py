"""A site that speaks the real wire protocol to a real dvla-server process, and can be told
to break it (tests/component/conftest.py's WireSite, pointed at a port instead of an
in-process server, with the experiment's own manifest and initial weights)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import grpc
import numpy as np

from dvla.client.backends.numpy_backend import NumpyBackend, initial_scope
from dvla.client.transfer import upload_messages
from dvla.common.chunkwire import federation_stub
from dvla.common.codec import StreamFormat, StreamVerifier, stream_digest
from dvla.common.config import ExperimentConfig, NumpyBackendConfig, load_config
from dvla.common.tensors import Manifest, f32_to_bf16_bits, flatten_f32
from dvla.common.wire import DTYPE_TO_PB, format_from_pb
from dvla.v1 import federation_pb2 as pb

# No client-side send limit: a hostile site may send what it likes, the server must cope.
CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", 64 << 20),
    ("grpc.max_send_message_length", -1),
]


class Experiment:
    """What a wire site needs from the experiment file: the manifest, the initial scope."""

    def __init__(self, config: Path) -> None:
        self.exp: ExperimentConfig = load_config(config)
        assert isinstance(self.exp.backend, NumpyBackendConfig)
        self.backend_cfg = self.exp.backend
        self.manifest: Manifest = NumpyBackend(self.backend_cfg, site_id="x").manifest()
        self.initial = flatten_f32(self.manifest, initial_scope(self.backend_cfg))
        self.chunk_size = self.exp.transfer.chunk_size_bytes
        self.compression = self.exp.transfer.compression

    @property
    def numel(self) -> int:
        return self.manifest.numel


class WireSite:
    def __init__(self, address: str, site_id: str, experiment: Experiment) -> None:
        self.address = address
        self.site_id = site_id
        self.x = experiment
        self.token = ""
        self.channel = grpc.insecure_channel(address, options=CHANNEL_OPTIONS)
        self.stub = federation_stub(self.channel)

    def reconnect(self) -> None:
        self.channel.close()
        self.channel = grpc.insecure_channel(self.address, options=CHANNEL_OPTIONS)
        self.stub = federation_stub(self.channel)

    def close(self) -> None:
        self.channel.close()

    # ------------------------------------------------------------------ unary
    def register(
        self,
        manifest: Manifest | None = None,
        init_sha: bytes | None = None,
        samples: int = 10,
        site_id: str | None = None,
    ) -> pb.RegisterResponse:
        m = manifest or self.x.manifest
        resp = self.stub.Register(
            pb.RegisterRequest(
                site_id=site_id or self.site_id,
                software_version="wire-test",
                manifest=[
                    pb.TensorSpec(name=s.name, shape=list(s.shape), dtype=DTYPE_TO_PB[s.dtype])
                    for s in m.tensors
                ],
                initial_sha256=init_sha or stream_digest(self.x.initial, self.x.chunk_size),
                backend="wire",
                supports_proximal=True,
                num_train_samples=samples,
            ),
            timeout=30,
            wait_for_ready=True,
        )
        if site_id is None:
            self.token = resp.session_token
        return resp

    def wait(self, after: int = 0, max_wait: float = 10) -> pb.WaitRoundResponse:
        return self.stub.WaitRound(
            pb.WaitRoundRequest(
                site_id=self.site_id,
                session_token=self.token,
                after_round=after,
                max_wait_s=max_wait,
            ),
            timeout=max_wait + 30,
        )

    def heartbeat(self, round: int) -> bool:
        return bool(
            self.stub.Heartbeat(
                pb.HeartbeatRequest(
                    site_id=self.site_id, session_token=self.token, round=round, state="training"
                ),
                timeout=30,
            ).round_open
        )

    # ------------------------------------------------------------------ streams
    def download(self, round: int) -> np.ndarray:
        """The round's global scope as bf16 bits (the whole stream, verified)."""
        verifier: StreamVerifier | None = None
        buf = bytearray()
        for msg in self.stub.Download(
            pb.DownloadRequest(site_id=self.site_id, session_token=self.token, round=round),
            timeout=60,
        ):
            item = msg.WhichOneof("item")
            if item == "header":
                fmt, _ = format_from_pb(msg.header)
                verifier = StreamVerifier(fmt)
                buf = bytearray(fmt.total_raw_bytes)
            elif item == "chunk":
                assert verifier is not None
                c = msg.chunk
                raw = verifier.accept(
                    c.seq, c.raw_offset_bytes, c.raw_length_bytes, c.frame, c.raw_xxh3_64
                )
                buf[c.raw_offset_bytes : c.raw_offset_bytes + len(raw)] = raw
            else:
                assert verifier is not None
                t = msg.trailer
                verifier.finish(t.num_chunks, t.total_raw_bytes, t.sha256)
        return np.frombuffer(bytes(buf), dtype=np.uint16)

    def messages(
        self,
        raw: bytes,
        *,
        round: int,
        kind: int,
        itemsize: int,
        samples: int = 10,
        episodes: int = 0,
        metrics: dict[str, float] | None = None,
        sha: bytes | None = None,
        start_seq: int = 0,
    ) -> list[pb.UploadRequest]:
        fmt = StreamFormat(self.x.compression, self.x.chunk_size, itemsize, len(raw))
        return list(
            upload_messages(
                site_id=self.site_id,
                token=self.token,
                round=round,
                kind="initial" if kind == pb.PAYLOAD_KIND_INITIAL else "delta",
                raw=memoryview(raw),
                sha256=sha or stream_digest(raw, self.x.chunk_size),
                fmt=fmt,
                level=None,
                start_seq=start_seq,
                num_samples=samples,
                num_episodes=episodes,
                metrics=metrics if metrics is not None else {"train_loss": 1.0},
                threads=1,
                wire_dtype="float32" if itemsize == 4 else "bfloat16",
            )
        )

    def upload(
        self,
        msgs: Iterable[pb.UploadRequest],
        timeout: float = 60,
        metadata: list[tuple[str, str]] | None = None,
    ) -> pb.UploadResponse:
        return self.stub.Upload(iter(list(msgs)), timeout=timeout, metadata=metadata)

    def upload_initial(self) -> pb.UploadResponse:
        return self.upload(
            self.messages(
                self.x.initial.tobytes(), round=0, kind=pb.PAYLOAD_KIND_INITIAL, itemsize=4
            )
        )

    def delta_bits(self, value: float) -> bytes:
        return f32_to_bf16_bits(np.full(self.x.numel, value, np.float32)).tobytes()

    def delta_messages(self, round: int, value: float, **kw: object) -> list[pb.UploadRequest]:
        return self.messages(
            self.delta_bits(value), round=round, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2, **kw
        )  # type: ignore[arg-type]
