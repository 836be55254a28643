"""The gRPC servicer: translate requests, delegate to the Federation, map errors to status."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import structlog

from dvla.common.chunkwire import ChunkMessage
from dvla.common.codec import StreamError, StreamFormat
from dvla.common.memory import release_free_heap
from dvla.common.peer_text import clip, echo
from dvla.common.pipeline import BufferPool, OrderedWorker
from dvla.common.shard import ShardDeclaration
from dvla.common.streams import WIRE_DTYPES, scope_format
from dvla.common.tensors import MAX_TENSORS, Manifest, TensorSpec
from dvla.common.tls import peer_common_name
from dvla.common.wire import (
    DTYPE_FROM_PB,
    REASON_KEY,
    format_from_pb,
    header_to_pb,
    round_config_to_pb,
    shard_from_pb,
)
from dvla.server.broadcast import BroadcastFailed
from dvla.server.federation import Federation
from dvla.server.sites import FederationError, check_site_id
from dvla.server.streams import StreamGuard, Ticket
from dvla.server.upload_rules import check_metrics, check_sample_count
from dvla.server.uploads import UploadRecord, UploadSession
from dvla.v1 import federation_pb2 as pb
from dvla.v1 import federation_pb2_grpc as pb_grpc

log = structlog.get_logger("dvla.server")

_STREAM_CODES = {
    "bad_checksum": grpc.StatusCode.DATA_LOSS,
    "bad_digest": grpc.StatusCode.DATA_LOSS,
    "chunk_too_large": grpc.StatusCode.RESOURCE_EXHAUSTED,
}
_KIND_FROM_PB = {pb.PAYLOAD_KIND_INITIAL: "initial", pb.PAYLOAD_KIND_DELTA: "delta"}
_ACTION_TO_PB = {
    "WAIT": pb.ROUND_ACTION_WAIT,
    "TRAIN": pb.ROUND_ACTION_TRAIN,
    "DONE": pb.ROUND_ACTION_DONE,
    "UPLOAD_INITIAL": pb.ROUND_ACTION_UPLOAD_INITIAL,
}
# A status message travels in the trailing metadata (gRPC refuses ~8 KB and more there):
# whatever a peer sent, what is echoed back stays well under that.
_MAX_STATUS_CHARS = 1024
_MAX_LABEL_CHARS = 64  # software_version, backend: free text a site declares
# Upload chunks the server checks or queues at once, all streams together, each with
# its decode buffer (a stream still holds the one message it read while it waits). A
# stream alone uses at most 4 (one checked, two queued, one waiting for the queue), so
# two sites never wait for each other; with no bound, 32 streams could hold 128 chunks
# and a decode buffer each (32 sites at 10 M parameters with 8 MiB HTTP/2 windows:
# server peak RSS 808 MB, 594 MB with the pool).
UPLOAD_CHUNKS_IN_FLIGHT = 8


def _label(value: str, what: str) -> str:
    if len(value) > _MAX_LABEL_CHARS or not value.isprintable():
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_metadata",
            f"{what} {echo(value)} is not valid: at most {_MAX_LABEL_CHARS} printable characters",
        )
    return value


# A site declares the plugins of one experiment: a few (strategy, policy, codec, runtime).
_MAX_PLUGINS = 16


def _plugins(request: pb.RegisterRequest) -> list[dict[str, str]]:
    """The plugins a registrant declares, each field a bounded label."""
    if len(request.plugins) > _MAX_PLUGINS:
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_metadata",
            f"{len(request.plugins)} plugins declared; at most {_MAX_PLUGINS}",
        )
    return [
        {
            "kind": _label(p.kind, "plugin kind"),
            "name": _label(p.name, "plugin name"),
            "distribution": _label(p.distribution, "plugin distribution"),
            "version": _label(p.version, "plugin version"),
        }
        for p in request.plugins
    ]


# What a download posted ahead of its round (DownloadRequest.wait_s) may end with.
_NO_ROUND_YET = frozenset({"round_not_open", "not_selected"})


class FederationServicer(pb_grpc.FederationServicer):
    def __init__(
        self,
        fed: Federation,
        software_version: str,
        require_identity: bool = False,
        guard: StreamGuard | None = None,
    ) -> None:
        self.fed = fed
        self.version = software_version
        # With mutual TLS a site acts only under the id its certificate names.
        self.require_identity = require_identity
        s = fed.exp.server
        self.upload_buffers = BufferPool(UPLOAD_CHUNKS_IN_FLIGHT, fed.exp.transfer.chunk_size_bytes)
        self.guard = guard or StreamGuard(
            s.max_unidentified_streams,
            s.stream_first_message_s,
            s.stream_stall_s,
            lambda reason: fed.metrics.updates_rejected.labels(reason=reason).inc(),
        )

    def _reject(
        self,
        context: grpc.ServicerContext,
        code: grpc.StatusCode,
        reason: str,
        message: str,
        **kv: object,
    ) -> None:
        self.fed.metrics.updates_rejected.labels(reason=reason).inc()
        kv = {k: clip(v) if isinstance(v, str) else v for k, v in kv.items()}
        message = message[:_MAX_STATUS_CHARS]
        log.warning("request.rejected", reason=reason, code=code.name, error=message, **kv)
        # The reason label travels in the trailers: sites decide on it, not on the text.
        context.set_trailing_metadata(((REASON_KEY, reason),))
        context.abort(code, message)

    def _identity(self, context: grpc.ServicerContext, site_id: str) -> None:
        """Every RPC names its site first: an exact, bounded id, the certificate's own."""
        check_site_id(site_id)
        if not self.require_identity:
            return
        cn = peer_common_name(context)
        if cn != site_id:
            raise FederationError(
                "PERMISSION_DENIED",
                "identity_mismatch",
                f"site id {site_id!r} does not match the client "
                f"certificate (CN {cn!r}); a site acts only as itself",
            )

    def _fail(self, context: grpc.ServicerContext, err: FederationError, **kv: object) -> None:
        self._reject(context, grpc.StatusCode[err.code], err.reason, str(err), **kv)

    # ---------------------------------------------------------------- unary RPCs
    def GetExperiment(self, request, context):  # type: ignore[no-untyped-def]
        try:
            self._identity(context, request.site_id)
        except FederationError as err:
            return self._fail(context, err, site=request.site_id)
        exp = self.fed.exp
        part = self.fed.partition
        return pb.GetExperimentResponse(
            experiment=exp.name,
            config_json=exp.canonical_json(),
            config_sha256=exp.config_hash(),
            partition_json=part.to_json() if part is not None else "",
        )

    def Register(self, request, context):  # type: ignore[no-untyped-def]
        try:
            self._identity(context, request.site_id)
            want = self.fed.expected_tensors
            if want is not None and len(request.manifest) != want:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "manifest_mismatch",
                    f"site {request.site_id!r} is refused: its scope manifest lists "
                    f"{len(request.manifest)} tensors, the experiment's {want}",
                )
            manifest = self._manifest(request)
            info = self.fed.register(
                request.site_id,
                manifest,
                request.initial_sha256.hex(),
                _label(request.software_version, "software_version"),
                _label(request.backend, "backend"),
                request.supports_proximal,
                request.num_train_samples,
                self._shard(request),
                _plugins(request),
            )
        except FederationError as err:
            return self._fail(context, err, site=request.site_id)
        # The registrant's manifest is the federation's (checked above), also when no site
        # has seeded the scope yet and this one may not (another is its bootstrap site).
        fmt = scope_format(self.fed.exp.transfer, manifest, "delta")
        return pb.RegisterResponse(
            experiment=self.fed.exp.name,
            session_token=info["token"],
            upload_initial=info["upload_initial"],
            completed_rounds=info["completed_rounds"],
            total_rounds=self.fed.total_rounds,
            upload_format=header_to_pb(fmt, WIRE_DTYPES["delta"], b""),
            heartbeat_interval_s=self.fed.exp.server.lease_s / 4,
        )

    @staticmethod
    def _shard(request) -> ShardDeclaration | None:  # type: ignore[no-untyped-def]
        """The registrant's declared training shard (None from a site that sends none)."""
        if not request.HasField("shard"):
            return None
        try:
            return shard_from_pb(request.shard)
        except ValueError as err:
            raise FederationError("INVALID_ARGUMENT", "bad_shard", str(err)) from None

    @staticmethod
    def _manifest(request) -> Manifest:  # type: ignore[no-untyped-def]
        """The registrant's manifest, checked in one pass (count, names, ranks, sizes)."""
        if not 0 < len(request.manifest) <= MAX_TENSORS:
            raise FederationError(
                "INVALID_ARGUMENT",
                "bad_manifest",
                f"manifest lists {len(request.manifest)} tensors; 1..{MAX_TENSORS} are valid",
            )

        def specs() -> Iterator[TensorSpec]:
            for t in request.manifest:
                if t.dtype not in DTYPE_FROM_PB:
                    raise ValueError(f"tensor {echo(t.name)} has no valid dtype")
                yield TensorSpec(t.name, tuple(t.shape), DTYPE_FROM_PB[t.dtype])

        try:
            return Manifest.of(specs())
        except ValueError as err:
            raise FederationError("INVALID_ARGUMENT", "bad_manifest", str(err)) from None

    def WaitRound(self, request, context):  # type: ignore[no-untyped-def]
        try:
            self._identity(context, request.site_id)
            action, plan = self.fed.wait_round(
                request.site_id, request.session_token, request.after_round, request.max_wait_s
            )
        except FederationError as err:
            return self._fail(context, err, site=request.site_id)
        resp = pb.WaitRoundResponse(
            action=_ACTION_TO_PB[action], completed_rounds=self.fed.completed
        )
        if plan is not None:
            resp.plan.CopyFrom(
                pb.RoundPlan(
                    round=plan.round,
                    local_steps=plan.local_steps,
                    # For sites of the previous version, which read only this field.
                    proximal_mu=float(plan.config.get("proximal_mu", 0.0)),
                    deadline_s=plan.deadline_s,
                    global_sha256=plan.global_sha256,
                    global_id=plan.global_id,
                    upload_committed_chunks=plan.upload_committed_chunks,
                    config=round_config_to_pb(plan.config),
                )
            )
        return resp

    def Heartbeat(self, request, context):  # type: ignore[no-untyped-def]
        try:
            self._identity(context, request.site_id)
            is_open = self.fed.heartbeat(request.site_id, request.session_token, request.round)
        except FederationError as err:
            return self._fail(context, err, site=request.site_id)
        return pb.HeartbeatResponse(round_open=is_open)

    # ---------------------------------------------------------------- streams
    def _ticket(self, context: grpc.ServicerContext) -> Ticket:
        """A place among the open streams, given back when the call ends however it ends."""
        ticket = self.guard.open(context, context.peer())
        context.add_callback(ticket.close)
        return ticket

    def Download(self, request, context) -> Iterator[pb.DownloadResponse]:  # type: ignore[no-untyped-def]
        try:
            ticket = self._ticket(context)
        except FederationError as err:
            self._fail(context, err)
            return
        try:
            yield from self._download(request, context, ticket)
        finally:
            ticket.close()

    def _download(self, request, context, ticket: Ticket) -> Iterator[pb.DownloadResponse]:  # type: ignore[no-untyped-def]
        ticket.progress()  # the request is the stream's one message from the site
        try:
            self._identity(context, request.site_id)
            if request.wait_s > 0:  # posted ahead of its round: held until it opens
                self.fed.authenticate(request.site_id, request.session_token)
                ticket.bind("download", request.site_id)  # one per site, held or not
                self.fed.wait_open(
                    request.round,
                    request.wait_s,
                    lambda: not ticket.cancelled and context.is_active(),
                    ticket.progress,  # waiting is not stalling
                )
                if ticket.cancelled or not context.is_active():
                    return  # the site cancelled it, or its fresh download replaced it
            image = self.fed.download(request.site_id, request.session_token, request.round)
            ticket.bind("download", request.site_id)  # after auth: nobody else's to replace
        except FederationError as err:
            if request.wait_s > 0 and err.reason in _NO_ROUND_YET:
                # Posted ahead, it found no round for its site (the round did not open in
                # time, or sampled others): the site asks again with its plan. An answer,
                # not a refusal: nothing is counted or logged.
                context.set_trailing_metadata(((REASON_KEY, err.reason),))
                context.abort(grpc.StatusCode[err.code], str(err)[:_MAX_STATUS_CHARS])
            self._fail(context, err, site=request.site_id)
            return
        if request.start_seq > image.fmt.num_chunks:
            self._reject(
                context,
                grpc.StatusCode.OUT_OF_RANGE,
                "bad_resume",
                f"start_seq {request.start_seq} is past the stream's {image.fmt.num_chunks} chunks",
            )
        # The broadcast may still be being encoded: each chunk goes out once it is, and
        # the stream's digest (in the header only if the encode is over) in the trailer.
        yield pb.DownloadResponse(
            header=header_to_pb(
                image.fmt, WIRE_DTYPES["broadcast"], image.sha256 if image.done else b""
            )
        )
        try:
            for ch in image.chunks(request.start_seq):
                yield ch  # serialized once, when the broadcast was encoded
                ticket.progress()  # the site took the chunk (a reader that stalls is cut off)
                self.fed.count_download(image.round, ch.raw_length, len(ch.frame))
                self.fed.touch(request.site_id)
            sha256 = image.wait()
        except BroadcastFailed as err:
            self._reject(
                context,
                grpc.StatusCode.UNAVAILABLE,
                "broadcast_unavailable",
                f"{err}; ask for the round plan again",
                site=request.site_id,
            )
            return
        yield pb.DownloadResponse(
            trailer=pb.StreamTrailer(
                num_chunks=image.fmt.num_chunks,
                total_raw_bytes=image.fmt.total_raw_bytes,
                sha256=sha256,
            )
        )

    def Upload(self, request_iterator, context):  # type: ignore[no-untyped-def]
        try:
            ticket = self._ticket(context)
        except FederationError as err:
            return self._fail(context, err)
        try:
            return self._upload(iter(request_iterator), context, ticket)
        finally:
            ticket.close()

    def _upload(self, it, context, ticket: Ticket):  # type: ignore[no-untyped-def]
        first = next(it, None)
        if first is None and (ticket.cancelled or not context.is_active()):
            # Cancelled (by the guard, or by the site) before a message came: nobody reads
            # this answer.
            return pb.UploadResponse(committed=False)
        ticket.progress()
        if first is None or first.WhichOneof("item") != "open":
            return self._reject(
                context,
                grpc.StatusCode.INVALID_ARGUMENT,
                "malformed",
                "an upload stream must start with an 'open' message",
            )
        o = first.open
        try:
            self._identity(context, o.site_id)
            kind, fmt, wire_dtype = self._open_format(o)
            check_sample_count(o.num_samples, o.num_episodes)
            check_metrics(dict(o.metrics))
            # One upload stream per site: claimed once the caller is known to be the site,
            # before the stream can touch the site's upload session.
            self.fed.authenticate(o.site_id, o.session_token)
            ticket.bind("upload", o.site_id)
            sess, replay = self.fed.open_upload(
                o.site_id,
                o.session_token,
                o.round,
                kind,
                fmt,
                wire_dtype,
                o.stream.sha256,
                o.start_seq,
            )
        except FederationError as err:
            return self._fail(context, err, site=o.site_id, round=o.round)
        if replay is not None:
            log.info("upload.replayed", site=o.site_id, round=o.round)
            return pb.UploadResponse(
                committed=True, duplicate=True, committed_chunks=fmt.num_chunks
            )
        assert sess is not None
        if not sess.stream_lock.acquire(blocking=False):
            return self._reject(
                context,
                grpc.StatusCode.ABORTED,
                "concurrent_stream",
                "another stream of this upload is still active; retry",
            )
        try:
            return self._consume(it, o, sess, context, ticket)
        except grpc.RpcError:
            # The site went away mid-stream; the session keeps what it committed.
            self._interrupted(o, sess, "cancelled")
            raise
        finally:
            sess.release_buffer()
            sess.stream_lock.release()

    def _open_format(self, o) -> tuple[str, StreamFormat, str]:  # type: ignore[no-untyped-def]
        kind = _KIND_FROM_PB.get(o.kind)
        if kind is None:
            raise FederationError(
                "INVALID_ARGUMENT", "malformed", "upload open needs a valid payload kind"
            )
        try:
            fmt, wire_dtype = format_from_pb(o.stream)
        except ValueError as err:
            raise FederationError("INVALID_ARGUMENT", "malformed", str(err)) from None
        return kind, fmt, wire_dtype

    def _consume(self, it, o, sess: UploadSession, context, ticket: Ticket):  # type: ignore[no-untyped-def]
        # Chunks are checked and spooled on a worker while this thread reads the next;
        # each holds a buffer of the server's pool from here until it is checked.
        pool = self.upload_buffers

        def check(item: tuple[ChunkMessage, bytearray]) -> None:
            c, buf = item
            try:
                sess.accept(
                    c.seq, c.raw_offset_bytes, c.raw_length_bytes, c.frame, c.raw_xxh3_64, buf
                )
            finally:
                pool.give(buf)

        pipe = OrderedWorker(check, name="dvla-upload", drop=lambda item: pool.give(item[1]))
        try:
            for msg in it:
                ticket.progress()
                item = msg.WhichOneof("item")
                if sess.kind == "delta" and not self.fed.accepting(sess.round):
                    raise FederationError(
                        "FAILED_PRECONDITION",
                        "round_closed",
                        f"round {sess.round} is closed; late uploads are dropped",
                    )
                if item == "chunk":
                    buf = pool.take()
                    try:
                        pipe.put((msg.chunk, buf))
                    except BaseException:
                        pool.give(buf)
                        raise
                    self.fed.touch(o.site_id)
                elif item == "trailer":
                    pipe.finish()
                    return self._commit(o, sess, msg.trailer)
                else:
                    raise StreamError("malformed", "a second 'open' inside an upload stream")
            pipe.finish()
        except FederationError as err:
            pipe.close()
            self.fed.drop_session(sess)
            return self._fail(context, err, site=o.site_id, round=o.round)
        except StreamError as err:
            pipe.close()
            if err.reason in ("nonfinite", "bad_digest", "malformed"):
                self.fed.drop_session(sess)  # the update itself is bad: start over
            code = _STREAM_CODES.get(err.reason, grpc.StatusCode.INVALID_ARGUMENT)
            return self._reject(context, code, err.reason, str(err), site=o.site_id, round=o.round)
        finally:
            pipe.close()
            release_free_heap()  # the chunk buffers its messages took
        # The stream ended without a trailer (the site half-closed, or its link broke and
        # gRPC ended the stream before it marked the call cancelled): keep what arrived.
        self._interrupted(o, sess, "ended")
        return pb.UploadResponse(committed=False, committed_chunks=sess.committed_chunks)

    @staticmethod
    def _interrupted(o, sess: UploadSession, how: str) -> None:  # type: ignore[no-untyped-def]
        log.info(
            "upload.interrupted",
            site=o.site_id,
            round=o.round,
            how=how,
            committed_chunks=sess.committed_chunks,
            num_chunks=sess.fmt.num_chunks,
        )

    def _commit(self, o, sess: UploadSession, t) -> pb.UploadResponse:  # type: ignore[no-untyped-def]
        try:
            path = sess.finish(t.num_chunks, t.total_raw_bytes, t.sha256)
        except OSError:
            if sess.kind == "delta" and not self.fed.accepting(sess.round):
                # The round closed and its spool directory went while this stream ran.
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "round_closed",
                    f"round {sess.round} is closed; late uploads are dropped",
                ) from None
            raise
        record = UploadRecord(
            o.site_id,
            o.round,
            sess.kind,
            t.sha256.hex(),
            o.num_samples,
            o.num_episodes,
            dict(o.metrics),
            sess.fmt.total_raw_bytes,
            sess.wire_bytes,
            path,
        )
        self.fed.commit_upload(sess, record)
        return pb.UploadResponse(committed=True, committed_chunks=sess.fmt.num_chunks)
