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
import time
from collections.abc import Iterator
from typing import Any, Protocol

import grpc
import structlog

from dvla.common.wire import REASON_KEY
from dvla.v1 import federation_pb2 as pb

# Codes a site rides out by reconnecting and retrying (server restart, network blip, the
# server's stream limits or gRPC's concurrency cap).
TRANSIENT = frozenset(
    {"UNAVAILABLE", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED", "ABORTED", "CANCELLED"}
)
# Codes that mean "the server will not take this": retrying the same request cannot help.
REFUSALS = frozenset({"FAILED_PRECONDITION", "PERMISSION_DENIED", "INVALID_ARGUMENT"})
# The reason of an upload the site cancelled because nothing moved (GrpcTransport.upload).
STALLED = "upload_stalled"
log = structlog.get_logger("dvla.client")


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

    def unmask(self, req: pb.UnmaskReply) -> Any: ...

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


class _Watched:
    """An upload's messages, timed as gRPC takes them: how long the stream has waited on
    the link (not on the site producing its next message, a chunk still being cast)."""

    def __init__(self, messages: Iterator[Any]) -> None:
        self._it = messages
        self._lock = threading.Lock()
        self._producing = False
        self._since = time.monotonic()  # the last message taken (or the call's start)
        self.taken = 0

    def __iter__(self) -> _Watched:
        return self

    def __next__(self) -> Any:
        with self._lock:
            self._producing = True
        try:
            msg = next(self._it)
        finally:
            with self._lock:
                self._producing = False
                self._since = time.monotonic()
        self.taken += 1
        return msg

    def idle_s(self) -> float:
        """Seconds the stream has waited on the link: since gRPC last took a message
        (after the last one: since the trailer went, waiting for the answer)."""
        with self._lock:
            return 0.0 if self._producing else time.monotonic() - self._since


class GrpcTransport:
    """The protocol over a gRPC channel (``common/chunkwire``'s stub: chunks skip protobuf)."""

    polls_ahead = True  # calls share the channel: a long poll may run beside an upload
    # Seconds an upload may move nothing before it is cancelled and retried; the site
    # sets the experiment's server.stream_stall_s (the server cuts off a stream idle for
    # that long too). The default is that key's.
    upload_stall_s = 120.0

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

    def unmask(self, req: pb.UnmaskReply) -> pb.UnmaskAck:
        try:
            resp: pb.UnmaskAck = self.stub.Unmask(req, timeout=30)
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
        """One upload stream. gRPC takes the messages on a thread of its own; a link or
        server that stops taking them (flow control that never reopens, a server-side
        cancel the site never hears of) would hold the call for ever, so a stream that
        moves nothing for ``upload_stall_s`` is cancelled and answered as a transient
        error: the site retries and resumes it."""
        watched = _Watched(messages)
        call = self.stub.Upload.future(watched, timeout=timeout_s)
        stall_s = self.upload_stall_s
        stalled = False
        while True:
            try:
                resp: pb.UploadResponse = call.result(timeout=min(1.0, stall_s / 4))
                return resp
            except grpc.FutureTimeoutError:
                idle_s = watched.idle_s()
                if idle_s > stall_s:
                    stalled = True
                    log.warning(
                        "upload.stalled",
                        idle_s=round(idle_s, 3),
                        messages_sent=watched.taken,
                        stall_s=stall_s,
                    )
                    call.cancel()
            except (grpc.RpcError, grpc.FutureCancelledError) as err:
                if stalled:
                    raise TransportError(
                        "DEADLINE_EXCEEDED",
                        f"the upload stalled: nothing moved for {stall_s:g} s "
                        f"(server.stream_stall_s) after {watched.taken} messages; retrying",
                        STALLED,
                    ) from None
                if isinstance(err, grpc.RpcError):
                    raise from_rpc_error(err) from None
                raise TransportError("CANCELLED", "the upload was cancelled") from None

    def close(self) -> None:
        self.channel.close()
