"""The bulk streams of the API: a round's download and a site's upload, carrier-free.

A download is one request in, the broadcast's messages out; an upload is the site's
messages in (an open, chunks, a trailer), one response out. Each stream takes a place
among the open streams (``server/streams.py``) before it reads anything, held until the
call ends however it ends, and every refusal is a counted ``FederationError``.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import structlog

from dvla.common.chunkwire import ChunkMessage
from dvla.common.codec import StreamError, StreamFormat
from dvla.common.diskfull import REASON as DISK_FULL
from dvla.common.diskfull import disk_full
from dvla.common.memory import release_free_heap
from dvla.common.pipeline import BufferPool, OrderedWorker
from dvla.common.streams import wire_dtype_of
from dvla.common.wire import format_from_pb, header_to_pb
from dvla.server.admission import Admission
from dvla.server.broadcast import BroadcastFailed
from dvla.server.caller import Caller
from dvla.server.federation import Federation
from dvla.server.refusals import count_refusal, refusing
from dvla.server.sites import FederationError
from dvla.server.streams import StreamGuard, Ticket
from dvla.server.upload_rules import check_metrics, check_sample_count
from dvla.server.uploads import UploadRecord, UploadSession
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.server")

# The status each broken-stream reason answers with (INVALID_ARGUMENT for the others).
_STREAM_CODES = {
    "bad_checksum": "DATA_LOSS",
    "bad_digest": "DATA_LOSS",
    "chunk_too_large": "RESOURCE_EXHAUSTED",
}
# Refusals of the update's own bytes: the session is dropped and the site starts over.
_BAD_UPDATE = frozenset({"nonfinite", "bad_digest", "malformed", "codec_scale", "codec_index"})
_KIND_FROM_PB = {pb.PAYLOAD_KIND_INITIAL: "initial", pb.PAYLOAD_KIND_DELTA: "delta"}
# What a download posted ahead of its round (DownloadRequest.wait_s) may end with.
_NO_ROUND_YET = frozenset({"round_not_open", "not_selected"})


class Transfers:
    def __init__(
        self, fed: Federation, guard: StreamGuard, buffers: BufferPool, admission: Admission
    ) -> None:
        self.fed = fed
        self.guard = guard
        self.buffers = buffers  # the upload chunks checked or queued at once, all streams
        self.admission = admission  # who may act as which site

    def _ticket(self, caller: Caller) -> Ticket:
        """A place among the open streams, given back when the call ends however it ends."""
        with refusing(self.fed.metrics):
            ticket = self.guard.open(caller.call, caller.peer)
        caller.call.add_callback(ticket.close)
        return ticket

    # ------------------------------------------------------------------ download
    def download(self, request: pb.DownloadRequest, caller: Caller) -> Iterator[Any]:
        """The round's broadcast: a header, its chunks from ``start_seq``, a trailer."""
        ticket = self._ticket(caller)
        try:
            yield from self._download(request, caller, ticket)
        finally:
            ticket.close()

    def _download(
        self, request: pb.DownloadRequest, caller: Caller, ticket: Ticket
    ) -> Iterator[Any]:
        ticket.progress()  # the request is the stream's one message from the site

        def alive() -> bool:
            return not ticket.cancelled and caller.call.is_active()

        try:
            self.admission.check(caller, request.site_id)
            if request.wait_s > 0:  # posted ahead of its round: held until it opens
                self.fed.authenticate(request.site_id, request.session_token)
                ticket.bind("download", request.site_id)  # one per site, held or not
                # Waiting is not stalling: the wait reports progress.
                self.fed.wait_open(request.round, request.wait_s, alive, ticket.progress)
                if not alive():
                    return  # the site cancelled it, or its fresh download replaced it
            image = self.fed.download(request.site_id, request.session_token, request.round)
            ticket.bind("download", request.site_id)  # after auth: nobody else's to replace
        except FederationError as err:
            if not (request.wait_s > 0 and err.reason in _NO_ROUND_YET):
                count_refusal(self.fed.metrics, err, site=request.site_id)
            # Else posted ahead, it found no round for its site (the round did not open in
            # time, or sampled others): the site asks again with its plan. An answer, not
            # a refusal: nothing is counted or logged.
            raise
        if request.start_seq > image.fmt.num_chunks:
            raise count_refusal(
                self.fed.metrics,
                FederationError(
                    "OUT_OF_RANGE",
                    "bad_resume",
                    f"start_seq {request.start_seq} is past the stream's "
                    f"{image.fmt.num_chunks} chunks",
                ),
            )
        # The broadcast may still be being encoded: each chunk goes out once it is, and
        # the stream's digest (in the header only if the encode is over) in the trailer.
        yield pb.DownloadResponse(
            header=header_to_pb(
                image.fmt,
                wire_dtype_of(self.fed.exp.transfer, "broadcast"),
                image.sha256 if image.done else b"",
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
            raise count_refusal(
                self.fed.metrics,
                FederationError(
                    "UNAVAILABLE", "broadcast_unavailable", f"{err}; ask for the round plan again"
                ),
                site=request.site_id,
            ) from err
        yield pb.DownloadResponse(
            trailer=pb.StreamTrailer(
                num_chunks=image.fmt.num_chunks,
                total_raw_bytes=image.fmt.total_raw_bytes,
                sha256=sha256,
            )
        )

    # ------------------------------------------------------------------ upload
    def upload(self, requests: Iterable[Any], caller: Caller) -> pb.UploadResponse:
        """A site's upload stream: an open, its chunks, a trailer (or a resumable end)."""
        ticket = self._ticket(caller)
        try:
            return self._upload(iter(requests), caller, ticket)
        except OSError as err:
            full = disk_full(err)
            if full is None:
                raise
            raise self._disk_full(full) from err
        finally:
            ticket.close()

    def _disk_full(self, err: OSError) -> FederationError:
        """The refusal of an upload that met a full disk (its spool, session or record),
        and the federation halted: the server stops with exit 6 instead of leaving the
        round to wait for an upload that cannot be kept. The session stays on disk, so
        the site resumes it once the server is back with space."""
        self.fed.halt(err)
        return count_refusal(
            self.fed.metrics,
            FederationError(
                "UNAVAILABLE",
                DISK_FULL,
                f"the server's disk is full ({err.strerror}); it stops, and resumes from "
                "its last checkpoint once its operator frees space: retry then",
            ),
        )

    def _upload(self, it: Iterator[Any], caller: Caller, ticket: Ticket) -> pb.UploadResponse:
        first = next(it, None)
        if first is None and (ticket.cancelled or not caller.call.is_active()):
            # Cancelled (by the guard, or by the site) before a message came: nobody reads
            # this answer.
            return pb.UploadResponse(committed=False)
        ticket.progress()
        if first is None or first.WhichOneof("item") != "open":
            raise count_refusal(
                self.fed.metrics,
                FederationError(
                    "INVALID_ARGUMENT",
                    "malformed",
                    "an upload stream must start with an 'open' message",
                ),
            )
        o = first.open
        with refusing(self.fed.metrics, site=o.site_id, round=o.round):
            self.admission.check(caller, o.site_id)
            kind, fmt, wire_dtype = _open_format(o)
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
                o.secagg if o.HasField("secagg") else None,
            )
        if replay is not None:
            log.info("upload.replayed", site=o.site_id, round=o.round)
            return pb.UploadResponse(
                committed=True, duplicate=True, committed_chunks=fmt.num_chunks
            )
        assert sess is not None
        if not sess.stream_lock.acquire(blocking=False):
            raise count_refusal(
                self.fed.metrics,
                FederationError(
                    "ABORTED",
                    "concurrent_stream",
                    "another stream of this upload is still active; retry",
                ),
            )
        try:
            return self._consume(it, o, sess, ticket)
        except caller.gone:
            # The site went away mid-stream; the session keeps what it committed.
            _interrupted(o, sess, "cancelled")
            raise
        finally:
            sess.release_buffer()
            sess.stream_lock.release()

    def _consume(
        self, it: Iterator[Any], o: pb.UploadOpen, sess: UploadSession, ticket: Ticket
    ) -> pb.UploadResponse:
        # Chunks are checked and spooled on a worker while this thread reads the next;
        # each holds a buffer of the server's pool from here until it is checked.
        pool = self.buffers

        def check(item: tuple[ChunkMessage, bytearray]) -> None:
            c, buf = item
            try:
                sess.accept(
                    c.seq,
                    c.raw_offset_bytes,
                    c.raw_length_bytes,
                    c.frame,
                    c.raw_xxh3_64,
                    buf,
                    (c.codec, c.codec_block_size, c.codec_scales),
                )
            finally:
                pool.give(buf)

        pipe = OrderedWorker(check, name="dvla-upload", drop=lambda item: pool.give(item[1]))
        try:
            for msg in it:
                ticket.progress()
                item = msg.WhichOneof("item")
                if sess.kind == "delta" and not self.fed.accepting(sess.round):
                    raise _round_closed(sess.round)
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
            count_refusal(self.fed.metrics, err, site=o.site_id, round=o.round)
            raise
        except StreamError as err:
            pipe.close()
            if err.reason in _BAD_UPDATE:
                self.fed.drop_session(sess)  # the update itself is bad: start over
            code = _STREAM_CODES.get(err.reason, "INVALID_ARGUMENT")
            raise count_refusal(
                self.fed.metrics,
                FederationError(code, err.reason, str(err)),
                site=o.site_id,
                round=o.round,
            ) from err
        finally:
            pipe.close()
            release_free_heap()  # the chunk buffers its messages took
        # The stream ended without a trailer (the site half-closed, or its link broke and
        # the carrier ended the stream before it marked the call cancelled): keep what
        # arrived.
        _interrupted(o, sess, "ended")
        return pb.UploadResponse(committed=False, committed_chunks=sess.committed_chunks)

    def _commit(self, o: pb.UploadOpen, sess: UploadSession, t: Any) -> pb.UploadResponse:
        try:
            path = sess.finish(t.num_chunks, t.total_raw_bytes, t.sha256)
        except OSError:
            if sess.kind == "delta" and not self.fed.accepting(sess.round):
                # The round closed and its spool directory went while this stream ran.
                raise _round_closed(sess.round) from None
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
            norm=sess.norm,  # summed as it landed: the fold need not read it back for it
        )
        self.fed.commit_upload(sess, record, o.secagg if o.HasField("secagg") else None)
        return pb.UploadResponse(committed=True, committed_chunks=sess.fmt.num_chunks)


def _round_closed(number: int) -> FederationError:
    return FederationError(
        "FAILED_PRECONDITION", "round_closed", f"round {number} is closed; late uploads are dropped"
    )


def _open_format(o: pb.UploadOpen) -> tuple[str, StreamFormat, str]:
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


def _interrupted(o: pb.UploadOpen, sess: UploadSession, how: str) -> None:
    log.info(
        "upload.interrupted",
        site=o.site_id,
        round=o.round,
        how=how,
        committed_chunks=sess.committed_chunks,
        num_chunks=sess.fmt.num_chunks,
    )
