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
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

import grpc
import structlog

from dvla.common.link_sizing import MIN_WINDOW_BYTES, PathMeter
from dvla.common.wire import REASON_KEY, client_channel_options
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


class _Timed:
    """A download's messages as they arrive, timed for the path meter: the bytes of its
    chunks after the first, over the time from the first chunk to the last (the header
    and the first chunk may have waited on the round to open or on the encode)."""

    def __init__(self, done: Callable[[int, float], None]) -> None:
        self._done = done

    def __call__(self, messages: Iterable[Any]) -> Iterator[Any]:
        first = last = 0.0
        nbytes = chunks = 0
        for msg in messages:
            item = msg.WhichOneof("item")
            if item == "chunk":
                last = time.perf_counter()
                if chunks:
                    nbytes += len(msg.chunk.frame)
                else:
                    first = last
                chunks += 1
            elif item == "trailer" and chunks > 1:
                self._done(nbytes, last - first)
            yield msg


class EarlyDownload:
    """A download stream started ahead of its round (``GrpcTransport.download_ahead``)."""

    def __init__(self, call: Any, round: int, timed: _Timed | None = None) -> None:
        self.call, self.round, self._timed = call, round, timed

    def messages(self) -> Iterator[Any]:
        try:
            yield from (self.call if self._timed is None else self._timed(self.call))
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
        self.meter = PathMeter()
        # Set by adapt_download_window: how to dial a channel of given options, and the
        # download window the channel has (None: gRPC's probe).
        self._dial: Callable[[list[tuple[str, int]]], grpc.Channel] | None = None
        self.download_window_bytes: int | None = None
        self._retired: list[grpc.Channel] = []

    def adapt_download_window(self, dial: Callable[[list[tuple[str, int]]], grpc.Channel]) -> None:
        """Size the download window from the path from now on (the experiment leaves
        transfer.download_window_bytes unset): after each download, where the measured
        path calls for a larger window than the channel has, later calls go over a new
        channel ``dial`` makes with it (common/link_sizing.py)."""
        self._dial = dial

    def _timed_unary(self, call: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        resp = call()
        self.meter.round_trip(time.perf_counter() - t0)
        return resp

    def note_download(self, nbytes: int, seconds: float) -> None:
        """A download moved ``nbytes`` in ``seconds``: measured, and the channel re-dialled
        where the path now calls for a larger window."""
        self.meter.download(nbytes, seconds)
        want = self.meter.window()
        if self._dial is None or want is None or want <= MIN_WINDOW_BYTES:
            return  # gRPC's probe does as well as a fixed window this small
        if self.download_window_bytes is not None and want <= self.download_window_bytes:
            return  # only ever upwards: a site re-dials at most twice
        self._redial(want)

    def _redial(self, window: int) -> None:
        """Later calls over a new channel with ``window``; calls in flight keep the old
        one, closed with the transport (a channel's options are fixed when it is made)."""
        from dvla.common.chunkwire import federation_stub

        assert self._dial is not None
        channel = self._dial(client_channel_options(window))
        # Connect now, while the site trains, not when the next call needs it.
        channel.subscribe(lambda _state: None, try_to_connect=True)
        self._retired.append(self.channel)
        self.channel, self.stub = channel, federation_stub(channel)
        self.download_window_bytes = window
        rtt, rate = self.meter.rtt_s, self.meter.rate_bytes_per_s
        log.info(
            "site.redialed",
            download_window_bytes=window,
            reason="path",
            rtt_s=round(rtt or 0.0, 4),
            rate_bytes_per_s=round(rate or 0.0),
        )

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
            resp: pb.RegisterResponse = self._timed_unary(
                lambda: self.stub.Register(req, timeout=30)
            )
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
            resp: pb.UnmaskAck = self._timed_unary(lambda: self.stub.Unmask(req, timeout=30))
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def heartbeat(self, req: pb.HeartbeatRequest) -> pb.HeartbeatResponse:
        try:
            resp: pb.HeartbeatResponse = self._timed_unary(
                lambda: self.stub.Heartbeat(req, timeout=10)
            )
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None
        return resp

    def download(self, req: pb.DownloadRequest) -> Iterator[Any]:
        try:
            yield from _Timed(self.note_download)(self.stub.Download(req))
        except grpc.RpcError as err:
            raise from_rpc_error(err) from None

    def download_ahead(self, req: pb.DownloadRequest) -> EarlyDownload:
        """Start a download now (``req.wait_s``: the server holds it until its round
        opens); its messages are read later, or it is cancelled."""
        return EarlyDownload(self.stub.Download(req), req.round, _Timed(self.note_download))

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
        for channel in (*self._retired, self.channel):
            channel.close()
