"""An upload the server stops taking mid-stream ends, within a bound, in the transient
error the site retries and resumes on (client/transport.py), never in a wait for ever;
a site still producing its next chunk (a delta being cast) is not taken for a stall."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
import pytest

from dvla.client.transport import STALLED, GrpcTransport, TransportError
from dvla.common.chunkwire import SERVICE, ChunkMessage
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, SERVER_OPTIONS
from dvla.v1 import federation_pb2 as pb

FRAME = b"\x5a" * (1 << 20)
NUM_CHUNKS = 96  # 96 MiB: far past any flow-control window and socket buffer


def _messages(num_chunks: int, slow: threading.Event | None = None) -> Iterator[Any]:
    yield pb.UploadRequest(open=pb.UploadOpen(site_id="site-0", round=1))
    for seq in range(num_chunks):
        yield ChunkMessage(seq, seq * len(FRAME), len(FRAME), FRAME, 0)
    if slow is not None:
        # The last chunk is still being cast: the site produces, the link waits on it.
        slow.wait(1.5)
    yield pb.UploadRequest(trailer=pb.StreamTrailer(num_chunks=num_chunks))


class _Server:
    """An Upload handler that reads ``hold_after`` messages and then stops reading (a
    server whose stream hangs), or reads them all and commits (``hold_after`` None)."""

    def __init__(self) -> None:
        self.hold_after: int | None = None
        self.released = threading.Event()
        self.read = 0

    def upload(self, requests: Iterator[bytes], context: grpc.ServicerContext) -> Any:
        for _ in requests:
            self.read += 1
            if self.hold_after is not None and self.read >= self.hold_after:
                self.released.wait(60)
                break
        return pb.UploadResponse(committed=True)


@pytest.fixture
def served() -> Iterator[tuple[_Server, GrpcTransport]]:
    fake = _Server()
    handler = grpc.stream_unary_rpc_method_handler(
        fake.upload,
        request_deserializer=lambda b: b,
        response_serializer=pb.UploadResponse.SerializeToString,
    )
    server = grpc.server(ThreadPoolExecutor(4), options=SERVER_OPTIONS)
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(SERVICE, {"Upload": handler}),)
    )
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    transport = GrpcTransport(grpc.insecure_channel(f"127.0.0.1:{port}", CLIENT_CHANNEL_OPTIONS))
    try:
        yield fake, transport
    finally:
        fake.released.set()
        transport.close()
        server.stop(grace=None).wait()


def test_an_upload_the_server_stops_taking_is_cancelled_and_retried(
    served: tuple[_Server, GrpcTransport],
) -> None:
    fake, transport = served
    fake.hold_after = 4
    transport.upload_stall_s = 1.0
    t0 = time.monotonic()
    with pytest.raises(TransportError) as raised:
        transport.upload(_messages(NUM_CHUNKS))
    took = time.monotonic() - t0
    err = raised.value
    # A transient code: the site's _call retries it (and resumes at the committed chunk).
    assert err.code == "DEADLINE_EXCEEDED" and err.transient, err
    assert err.reason == STALLED
    assert "nothing moved for 1 s" in err.details and "server.stream_stall_s" in err.details
    assert took < 15.0, f"the stalled upload took {took:.1f} s to end"
    assert fake.read == 4  # the hold was real: the server took no more


def test_a_site_still_producing_its_next_chunk_is_not_a_stall(
    served: tuple[_Server, GrpcTransport],
) -> None:
    fake, transport = served
    transport.upload_stall_s = 0.5
    resp = transport.upload(_messages(3, slow=threading.Event()))
    assert resp.committed
    assert fake.read == 5  # open, 3 chunks, trailer
