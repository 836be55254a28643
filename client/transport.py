"""How a site reaches the server: one interface, whatever carries the messages.

The site daemon (``client/site.py``) speaks the federation protocol (register, wait for a
round, download, upload, heartbeat) through a :class:`SiteTransport`. The messages are the
protocol's own (``dvla.v1`` protobuf, chunks on the fast path of ``common/chunkwire``);
a transport only carries them. Failures come back as one typed error,
:class:`TransportError`, carrying the status code name (gRPC's vocabulary, which every
transport maps onto) and the server's stable reason label (``round_closed``,
``manifest_mismatch``, ...): the site decides on those, never on an error's text.

Two transports exist: :class:`GrpcTransport` (``dvla-client --server``) and the task
transport of the push runtimes (``runtimes/push/site.py``: Flower, NVFlare), which replays the
messages a task brought and records the ones the site sends back.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any, Protocol

import grpc

from dvla.common.wire import REASON_KEY
from dvla.v1 import federation_pb2 as pb

# Codes a site rides out by reconnecting and retrying (server restart, network blip, the
# server's stream limits or gRPC's concurrency cap).
TRANSIENT = frozenset(
    {"UNAVAILABLE", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED", "ABORTED", "CANCELLED"}
)
# Codes that mean "the server will not take this": retrying the same request cannot help.
REFUSALS = frozenset({"FAILED_PRECONDITION", "PERMISSION_DENIED", "INVALID_ARGUMENT"})


class TransportError(RuntimeError):
    """A request the transport could not complete, typed by code and reason."""

    def __init__(self, code: str, details: str, reason: str = "") -> None:
        super().__init__(details)
        self.code = code  # a status code name: "UNAVAILABLE", "FAILED_PRECONDITION", ...
        self.details = details
        self.reason = reason  # the server's reason label; "" when the peer sent none

    @property
    def transient(self) -> bool:
        return self.code in TRANSIENT

    @property
    def refusal(self) -> bool:
        return self.code in REFUSALS

    def __str__(self) -> str:
        return f"{self.code}: {self.details}" if self.details else self.code


class SiteTransport(Protocol):
    """The federation protocol as a site sees it."""

    def get_experiment(self, req: pb.GetExperimentRequest, wait_s: float) -> Any: ...

    def register(self, req: pb.RegisterRequest) -> Any: ...

    def wait_round(
        self, req: pb.WaitRoundRequest, waker: threading.Event
    ) -> pb.WaitRoundResponse | None:
        """The long poll. ``waker`` is set when the answer is in; a caller that sets it
        first (the site stopping) gets None and the call is cancelled."""
        ...

    def heartbeat(self, req: pb.HeartbeatRequest) -> Any: ...

    def download(self, req: pb.DownloadRequest) -> Iterator[Any]: ...

    def upload(self, messages: Iterator[Any], timeout_s: float | None = None) -> Any: ...

    def close(self) -> None: ...


def from_rpc_error(err: grpc.RpcError) -> TransportError:
    """A gRPC failure as the site's typed error (the server's reason from trailers)."""
    code = err.code() if hasattr(err, "code") else None
    name = code.name if code is not None else "UNKNOWN"
    reason = ""
    try:
        for key, value in err.trailing_metadata() or ():  # type: ignore[attr-defined]
            if key == REASON_KEY:
                reason = value if isinstance(value, str) else value.decode(errors="replace")
    except (AttributeError, TypeError, ValueError):
        pass
    details = err.details() if hasattr(err, "details") else str(err)  # type: ignore[attr-defined]
    return TransportError(name, details or "", reason)


class EarlyDownload:
    """A download stream started ahead of its round (``GrpcTransport.download_ahead``)."""

    def __init__(self, call: Any, round: int) -> None:
        self.call, self.round = call, round

    def messages(self) -> Iterator[Any]:
        try:
            yield from self.call
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None

    def cancel(self) -> None:
        self.call.cancel()


class GrpcTransport:
    """The protocol over a gRPC channel (``common/chunkwire``'s stub: chunks skip protobuf)."""

    polls_ahead = True  # calls share the channel: a long poll may run beside an upload

    def __init__(self, channel: grpc.Channel) -> None:
        from dvla.common.chunkwire import federation_stub

        self.channel = channel
        self.stub = federation_stub(channel)

    def get_experiment(
        self, req: pb.GetExperimentRequest, wait_s: float
    ) -> pb.GetExperimentResponse:
        try:
            resp: pb.GetExperimentResponse = self.stub.GetExperiment(
                req, timeout=max(1.0, wait_s), wait_for_ready=True
            )
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def register(self, req: pb.RegisterRequest) -> pb.RegisterResponse:
        try:
            resp: pb.RegisterResponse = self.stub.Register(req, timeout=30)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def wait_round(
        self, req: pb.WaitRoundRequest, waker: threading.Event
    ) -> pb.WaitRoundResponse | None:
        fut = self.stub.WaitRound.future(req, timeout=req.max_wait_s + 20)
        fut.add_done_callback(lambda _f: waker.set())
        waker.wait()
        if not fut.done():
            fut.cancel()
            return None
        try:
            resp: pb.WaitRoundResponse = fut.result()
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def heartbeat(self, req: pb.HeartbeatRequest) -> pb.HeartbeatResponse:
        try:
            resp: pb.HeartbeatResponse = self.stub.Heartbeat(req, timeout=10)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def download(self, req: pb.DownloadRequest) -> Iterator[Any]:
        try:
            yield from self.stub.Download(req)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None

    def download_ahead(self, req: pb.DownloadRequest) -> EarlyDownload:
        """Start a download now (``req.wait_s``: the server holds it until its round
        opens); its messages are read later, or it is cancelled."""
        return EarlyDownload(self.stub.Download(req), req.round)

    def upload(self, messages: Iterator[Any], timeout_s: float | None = None) -> pb.UploadResponse:
        try:
            resp: pb.UploadResponse = self.stub.Upload(messages, timeout=timeout_s)
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def close(self) -> None:
        self.channel.close()
