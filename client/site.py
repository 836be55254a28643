"""The site daemon's loop: register, wait for a round, download, train, upload, repeat.

The site dials out; every failure of the link is ridden out by reconnecting with backoff
and re-registering (the server may have restarted and forgotten the session). Refusals
(wrong weights, wrong manifest, unsupported strategy) end the process with their reason.
"""

from __future__ import annotations

import functools
import json
import os
import random
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import structlog

from dvla.client.backend import PolicyBackend, TrainPlan
from dvla.client.metrics import ClientMetrics
from dvla.client.privacy import SiteStage, delta_pieces, install_stage, site_seed
from dvla.client.residual import ResidualStore
from dvla.client.scope_stream import ScopeStream
from dvla.client.secagg import FAULT_ENV as SECAGG_FAULT_ENV
from dvla.client.secagg import MaskedRound, SecAggRefused, SiteSecAgg
from dvla.client.secagg import fault as secagg_fault
from dvla.client.spool import DeltaSource, DeltaWriter, DownloadSpool, Spool
from dvla.client.transfer import ENCODE_THREADS, GlobalDownload, Sink, TransferStats, upload
from dvla.client.transport import EarlyDownload, SiteTransport, TransportError
from dvla.common import __version__, normalizer, plugins
from dvla.common.atomic import write_json_atomic
from dvla.common.codec import StreamError, StreamFormat
from dvla.common.config import ExperimentConfig
from dvla.common.streams import scope_format
from dvla.common.tensors import fast_kernels_loaded, preload_fast_kernels
from dvla.common.wire import DTYPE_TO_PB, round_config_from_pb, shard_to_pb
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.client")
T = TypeVar("T")
POLL_S = 20.0  # how long one long poll may wait for the next round


@dataclass
class _PollAhead:
    """The next long poll, sent as an upload's last message went out."""

    after_round: int
    waker: threading.Event
    answer: Future[pb.WaitRoundResponse]


def global_id(plan: pb.RoundPlan) -> bytes:
    """What names the round's global model in a site's spools: the plan's ``global_id``
    (a server of the previous version sent only the broadcast's stream digest)."""
    return plan.global_id or plan.global_sha256


class SiteRefused(RuntimeError):
    """The server refused this site for a reason retrying cannot fix."""

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason  # the server's stable label ("round_closed", ...)


class ServerUnreachable(RuntimeError):
    pass


class RoundMoved(RuntimeError):
    """The round this site works on is no longer open (server restart, round closed)."""


@dataclass
class Session:
    token: str
    heartbeat_s: float
    upload_initial: bool


class SiteDaemon:
    def __init__(
        self,
        transport: SiteTransport,
        exp: ExperimentConfig,
        site_id: str,
        backend: PolicyBackend,
        state_dir: Path,
        metrics: ClientMetrics,
        retry_budget_s: float = 600.0,
        initial_sha256: str | None = None,
    ) -> None:
        """``initial_sha256``: the scope's float32 digest where the caller knows it for
        this backend as built (runtimes/push/initial_digest.py); else it is taken here,
        a full pass over the scope."""
        self.transport = transport
        self.exp = exp
        self.site_id = site_id
        self.backend = backend
        self.state_dir = state_dir
        self.metrics = metrics
        self.retry_budget_s = retry_budget_s
        self.manifest = backend.manifest()
        # A spooled delta's digest is over the delta stream's chunks, and a lossy codec's
        # hold whole records (15 int8 records, 3,900 B, of a 4 KiB chunk_size_bytes):
        # checked in chunk_size_bytes, no codec spool matched and a restart retrained.
        self.spool = Spool(state_dir, scope_format(exp.transfer, self.manifest, "delta").chunk_size)
        preload_fast_kernels(self.manifest.numel)
        # The scope moves between the backend and the wire chunk by chunk: the daemon
        # holds no copy of it (issue 15).
        self.stream = ScopeStream(self.manifest, backend, exp.transfer.chunk_size_bytes)
        self.initial_sha256 = initial_sha256 or self.stream.f32_digest(threads=ENCODE_THREADS).hex()
        # Loaded beside the digest, and before the site joins: a site still loading them
        # in round 1 slowed that round for every site (32 sites on 2 cores: 10 s a round).
        fast_kernels_loaded()
        self.session: Session | None = None
        self.last_round = self._load_progress()
        self._stop = threading.Event()
        self._wakers: set[threading.Event] = set()
        self._ahead: _PollAhead | None = None
        self._early: EarlyDownload | None = None  # the next round's download, posted ahead
        self._normalizer_digest = ""  # of the pooled normalizer swapped in
        # Secure aggregation (client/secagg.py): the key, and the round being masked.
        self.secagg = (
            SiteSecAgg(site_id, state_dir, exp.config_hash()) if exp.privacy.secagg else None
        )
        self._masked: MaskedRound | None = None

    def rebind(self, transport: SiteTransport, exp: ExperimentConfig) -> None:
        """Carry on over a new transport (a push runtime's next task) with what a new
        daemon over the same backend would start from: no session, the progress recorded
        in site.json; the scope's digest taken when this one was built is kept."""
        self.transport, self.exp = transport, exp
        self.session = None
        self.last_round = self._load_progress()

    # ------------------------------------------------------------------ plumbing
    def _progress_path(self) -> Path:
        return self.state_dir / "site.json"

    def _load_progress(self) -> int:
        try:
            return int(json.loads(self._progress_path().read_text())["last_round"])
        except (OSError, ValueError, KeyError):
            return 0

    def _save_progress(self) -> None:
        # Not fsynced: it is written between a round's upload and the next round's plan,
        # where an fsync waited behind the journal commit of the round's spool writes
        # (40 ms RTT, 10 M: 80-90 ms in some rounds, the site's next download that much
        # later). A process crash keeps it; a machine crash may take it back a round or
        # leave it unreadable (read as 0), and the server, which knows what the site
        # uploaded, answers that site's long poll with the round it is in either way.
        write_json_atomic(
            self._progress_path(),
            {"last_round": self.last_round, "site_id": self.site_id},
            durable=False,
        )

    def stop(self) -> None:
        self._stop.set()
        self._drop_early()
        for w in list(self._wakers):
            w.set()

    def _call(self, what: str, fn: Callable[[], T], aborted_moves: bool = False) -> T:
        """Run ``fn`` with reconnect/backoff on transient errors and re-register on
        UNAUTHENTICATED; refusals raise SiteRefused."""
        deadline = time.monotonic() + self.retry_budget_s
        delay = 0.05
        while True:
            if self._stop.is_set():
                raise InterruptedError("stopped")
            try:
                if self.session is None:
                    self._register()
                return fn()
            except TransportError as err:
                if aborted_moves and err.code == "ABORTED":
                    raise RoundMoved(err.details) from None
                if err.code == "UNAUTHENTICATED":
                    log.info("site.reregister", during=what)
                    self.session = None
                elif err.transient:
                    log.info("server.retry", during=what, code=err.code, detail=err.details)
                    self.session = None if err.code == "UNAVAILABLE" else self.session
                elif err.refusal:
                    raise SiteRefused(f"{what}: {err.details}", err.reason) from None
                else:
                    raise
            except StreamError as err:
                log.warning("transfer.corrupt", during=what, error=str(err))
            self.metrics.reconnects.inc()
            if time.monotonic() > deadline:
                raise ServerUnreachable(
                    f"{what}: no answer from the server within {self.retry_budget_s:.0f} s"
                )
            self._stop.wait(delay * (1 + random.random()))
            delay = min(delay * 2, 5.0)

    def register_request(self) -> pb.RegisterRequest:
        return pb.RegisterRequest(
            site_id=self.site_id,
            software_version=__version__,
            manifest=[
                pb.TensorSpec(name=s.name, shape=list(s.shape), dtype=DTYPE_TO_PB[s.dtype])
                for s in self.manifest.tensors
            ],
            initial_sha256=bytes.fromhex(self.initial_sha256),
            backend=self.backend.name,
            supports_proximal=self.backend.supports_proximal,
            num_train_samples=self.backend.num_train_samples(),
            shard=shard_to_pb(self.backend.shard()),
            plugins=[pb.PluginVersion(**p) for p in plugins.used_records(self.exp, runtime=False)],
            # Optional in the backend contract: a backend without a dataset sends none.
            feature_stats=getattr(self.backend, "feature_stats", lambda: b"")(),
            secagg_public_key=self.secagg.public_key() if self.secagg is not None else b"",
        )

    def _register(self) -> None:
        resp = self.transport.register(self.register_request())
        self.session = Session(resp.session_token, resp.heartbeat_interval_s, resp.upload_initial)
        log.info(
            "site.registered",
            completed_rounds=resp.completed_rounds,
            total_rounds=resp.total_rounds,
            scope_params=self.manifest.numel,
        )

    @property
    def token(self) -> str:
        assert self.session is not None
        return self.session.token

    def _wait_round(
        self,
        after_round: int,
        max_wait_s: float,
        waker: threading.Event | None = None,
        token: str | None = None,
    ) -> pb.WaitRoundResponse:
        """The long poll, cancelled at once when the daemon is asked to stop (or when
        ``waker`` is set)."""
        req = pb.WaitRoundRequest(
            site_id=self.site_id,
            session_token=self.token if token is None else token,
            after_round=after_round,
            max_wait_s=max_wait_s,
        )
        waker = threading.Event() if waker is None else waker
        self._wakers.add(waker)
        try:
            if self._stop.is_set():
                raise InterruptedError("stopped")
            resp = self.transport.wait_round(req, waker)
        finally:
            self._wakers.discard(waker)
        if resp is None:
            raise InterruptedError("stopped")
        return resp

    def _poll_ahead(self, after_round: int) -> None:
        """Send the long poll for the round after ``after_round`` now, while the upload's
        answer is on its way back: the server holds it until that round opens, so a site
        that uploads last learns of the next round one round trip sooner (over a 40 ms
        RTT link a round was 0.42 s, of which 18 ms was that wait). Not after the initial
        upload: until it commits the server answers that poll with UPLOAD_INITIAL again.
        Only over a transport that multiplexes calls (gRPC); a push runtime's answers come
        with its tasks."""
        session = self.session
        if not getattr(self.transport, "polls_ahead", False) or session is None:
            return
        if self._ahead is not None:
            return  # a retried upload: the poll sent with its first attempt still stands
        ahead = _PollAhead(after_round, threading.Event(), Future())

        def poll() -> None:
            try:
                ahead.answer.set_result(
                    self._wait_round(after_round, POLL_S, ahead.waker, session.token)
                )
            except BaseException as err:  # handed to whoever takes the answer
                ahead.answer.set_exception(err)

        self._ahead = ahead
        threading.Thread(target=poll, daemon=True, name="dvla-poll-ahead").start()

    def _post_download(self, round: int) -> None:
        """Send round ``round``'s download request now, before that round opens: the
        server holds it until it does, so the broadcast flows as the plan does, not one
        round trip after it (the plan's answer, then the download's request: 40 ms of a
        0.37 s round at 1 Gbit/s and 40 ms RTT, 10 M parameters). ``_download`` uses it
        if its plan is for that round and starts from the first chunk, else cancels it.
        Only over a transport that multiplexes calls (gRPC)."""
        post = getattr(self.transport, "download_ahead", None)
        if post is None or self.session is None or round > self.exp.fl.rounds:
            return
        self._drop_early()
        self._early = post(
            pb.DownloadRequest(
                site_id=self.site_id,
                session_token=self.token,
                round=round,
                start_seq=0,
                wait_s=POLL_S,
            )
        )

    def _drop_early(self) -> None:
        early, self._early = self._early, None
        if early is not None:
            early.cancel()

    def _next_poll(self) -> pb.WaitRoundResponse:
        """The answer of the poll sent ahead, where it was sent for this point, else a new
        long poll. A poll ahead that failed is sent again here, under _call's retries."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            if ahead.after_round == self.last_round:
                try:
                    return ahead.answer.result()
                except TransportError as err:
                    log.debug("poll_ahead.failed", code=err.code)
            else:
                ahead.waker.set()  # asked for another point: cancelled
                self._drop_early()
        return self._wait_round(self.last_round, POLL_S)

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        while True:
            resp = self._call("wait_round", self._next_poll)
            if resp.action == pb.ROUND_ACTION_DONE:
                self._drop_early()
                log.info("experiment.done", completed_rounds=resp.completed_rounds)
                return
            if resp.action == pb.ROUND_ACTION_UPLOAD_INITIAL:
                self._upload_initial()
            elif resp.action == pb.ROUND_ACTION_TRAIN:
                self._round(resp.plan)
            elif resp.action == pb.ROUND_ACTION_UNMASK:
                self._unmask(resp.unmask)

    def _upload_initial(self) -> None:
        t = self.exp.transfer
        fmt = scope_format(t, self.manifest, "initial")
        stats = TransferStats()
        self._call(
            "upload_initial",
            lambda: upload(
                self.transport,
                site_id=self.site_id,
                token=self.token,
                round=0,
                kind="initial",
                raw=self.stream.f32_chunk,  # read from the backend as it is encoded
                sha256=bytes.fromhex(self.initial_sha256),
                fmt=fmt,
                level=t.zstd_level,
                start_seq=0,
                num_samples=max(1, self.backend.num_train_samples()),
                num_episodes=0,
                metrics={},
                stats=stats,
                timeout_s=None,
            ),
        )
        self._count("up", stats)
        log.info("upload.initial", raw_bytes=stats.raw_bytes, wire_bytes=stats.wire_bytes)

    def _count(self, direction: str, stats: TransferStats) -> None:
        self.metrics.transfer_bytes.labels(direction=direction, encoding="raw").inc(stats.raw_bytes)
        self.metrics.transfer_bytes.labels(direction=direction, encoding="wire").inc(
            stats.wire_bytes
        )

    def _unmask(self, req: pb.UnmaskRequest) -> None:
        """Reveal what the server needs to take the masks off the round's sum."""
        if self.secagg is None:
            raise SiteRefused(
                "the server asks to unmask a round, and this experiment has no secure aggregation",
                "bad_unmask",
            )
        if secagg_fault() == "stop":
            os.environ.pop(SECAGG_FAULT_ENV)  # once: continued (SIGCONT), it answers
            os.kill(os.getpid(), signal.SIGSTOP)
        try:
            reply = self.secagg.answer(req)
        except SecAggRefused as err:
            raise SiteRefused(str(err), "bad_unmask") from None
        if secagg_fault() == "lie" and reply.shares:
            y = bytearray(reply.shares[0].y)
            y[-1] ^= 1
            reply.shares[0].y = bytes(y)

        def send() -> object:
            reply.session_token = self.token  # a retry after a re-registration: the new one
            return self.transport.unmask(reply)

        try:
            self._call("unmask", send)
        except SiteRefused as err:
            if err.reason != "not_unmasking":
                raise
            # The round's unmasking ended without this reply (a restarted server that
            # counted the site lost before it was back): the round went on without it.
            log.warning("secagg.reveal_late", round=req.round, error=str(err))
            return
        log.info(
            "secagg.revealed",
            round=req.round,
            shares=len(reply.shares),
            seeds=len(reply.seeds),
        )

    def _masking(self, plan: pb.RoundPlan) -> MaskedRound | None:
        """The round's masking under secure aggregation (None: off)."""
        if self.secagg is None:
            return None
        if not plan.HasField("secagg"):
            raise SiteRefused(
                f"round {plan.round}'s plan carries no secure-aggregation roster and the "
                "experiment masks every upload: refusing to upload in the clear",
                "bad_roster",
            )
        try:
            return self.secagg.round(plan)
        except SecAggRefused as err:
            raise SiteRefused(str(err), "bad_roster") from None

    def _round(self, plan: pb.RoundPlan) -> None:
        structlog.contextvars.bind_contextvars(round=plan.round)
        self.metrics.round.set(plan.round)
        self._masked = self._masking(plan)
        spooled = self.spool.get(plan.round)
        delta: DeltaSource
        if spooled is None or spooled.global_sha256 != global_id(plan).hex():
            try:
                delta = self._train(plan)
            except RoundMoved as err:
                log.info("round.moved", error=str(err))
                return
        else:
            delta = spooled
            log.info(
                "upload.resume",
                from_chunk=plan.upload_committed_chunks,
                reason="delta found in the spool",
            )
        self._post_download(plan.round + 1)
        accepted = self._upload_delta(delta, plan.upload_committed_chunks)
        if isinstance(delta, DeltaWriter):
            # A late upload may end before the cast does: the next round's global must not
            # be written into the backend, nor its delta into the slot, under the writer.
            delta.join()
            if delta.seconds is not None:  # cast and spooled beside the upload
                log.info("delta.spooled", seconds=round(delta.seconds, 3))
        if self._masked is not None and self._masked.clipped:
            log.warning(
                "secagg.clipped",
                elements=self._masked.clipped,
                max_abs=self._masked.roster.fp.max_abs,
                detail="delta elements past privacy.secure_aggregation.max_abs were clipped",
            )
        self.last_round = plan.round
        self._save_progress()
        if accepted:
            self.metrics.rounds_completed.inc()

    def _download(self, plan: pb.RoundPlan) -> None:
        """Receive the round's global straight into the backend's tensors."""
        fmt = scope_format(self.exp.transfer, self.manifest, "broadcast")
        try:  # received chunks go to disk too, so a restarted process resumes the download
            spool: DownloadSpool | None = DownloadSpool(
                self.state_dir / "download", plan.round, global_id(plan)
            )
        except OSError as err:
            log.warning("download.spool_failed", error=str(err))
            spool = None
        codec = self.exp.transfer.codec("broadcast")
        # Under a lossy broadcast codec the chunks are its records: decoded into float32
        # here, so the delta the site trains is local - (the global it decoded).
        sink: Sink = (
            self.stream.write_global
            if codec is None
            else functools.partial(self.stream.write_global_records, codec)
        )
        dl = GlobalDownload(plan.round, plan.global_sha256, sink, spool, fmt, codec)
        if dl.resumed_from:
            log.info(
                "download.resumed",
                from_chunk=dl.resumed_from,
                num_chunks=fmt.num_chunks,
                reason="chunks found in the spool",
            )
        early, self._early = self._early, None
        if early is not None and (early.round != plan.round or dl.resumed_from):
            early.cancel()
            early = None
        t0 = time.perf_counter()
        ahead = False
        if early is not None:
            try:
                dl.run(self.transport, self.site_id, self.token, early.messages())
                ahead = True
            except TransportError as err:  # asked for again below, from where it stopped
                log.info("download.ahead_failed", code=err.code, reason=err.reason)
        if not ahead:
            self._call(
                "download",
                lambda: dl.run(self.transport, self.site_id, self.token),
                aborted_moves=True,
            )
        self._count("down", dl.stats)
        log.info(
            "download.done",
            wire_bytes=dl.stats.wire_bytes,
            seconds=round(time.perf_counter() - t0, 3),
            posted_ahead=ahead,
        )
        self.backend.scope_received()

    def _use_normalizer(self, data: bytes) -> None:
        """The pooled normalizer a plan carries, swapped in once (it does not change)."""
        if not data or normalizer.digest(data) == self._normalizer_digest:
            return
        set_normalizer = getattr(self.backend, "set_normalizer", None)
        if set_normalizer is None:
            raise SiteRefused(
                f"the server sends a pooled normalizer and backend {self.backend.name!r} "
                "has no normalizer to set (set_normalizer)",
                "bad_normalizer",
            )
        try:
            stats = normalizer.decode(data)
        except normalizer.NormalizerError as err:
            raise SiteRefused(f"the round's normalizer: {err}", "bad_normalizer") from None
        set_normalizer(stats, source="pooled")
        self._normalizer_digest = normalizer.digest(data)
        log.info(
            "site.normalizer",
            source="pooled",
            sha256=self._normalizer_digest[:16],
            features=sorted(stats),
        )

    def _train(self, plan: pb.RoundPlan) -> DeltaSource:
        # A key the experiment's strategy (as installed here) does not declare: refused.
        config = round_config_from_pb(plan, self.exp.fl.strategy.name)
        self._use_normalizer(plan.normalizer)
        self._download(plan)
        hb = threading.Thread(target=self._heartbeats, args=(plan.round,), daemon=True)
        stop_hb = threading.Event()
        self._hb_stop = stop_hb
        hb.start()
        t1 = time.perf_counter()
        try:
            result = self.backend.train(TrainPlan(plan.round, plan.local_steps, config))
        finally:
            stop_hb.set()
        train_s = time.perf_counter() - t1
        metrics = {k: float(v) for k, v in result.metrics.items()}
        self.metrics.train_seconds.set(train_s)
        if "train_loss" in metrics:
            self.metrics.train_loss.set(metrics["train_loss"])
        if "val_loss" in metrics:
            self.metrics.val_loss.set(metrics["val_loss"])
        if "steps_per_s" in metrics:
            self.metrics.steps_per_second.set(metrics["steps_per_s"])
        self.backend.save_personal(self.state_dir / "personal")
        log.info(
            "train.done",
            steps=plan.local_steps,
            seconds=round(train_s, 3),
            **{k: round(v, 6) for k, v in metrics.items()},
        )
        # The delta is cast and spooled chunk by chunk in the background (its digest is
        # taken on the way, for the upload's trailer); the upload reads each chunk from
        # the spool as soon as it is there.
        fmt = scope_format(self.exp.transfer, self.manifest, "delta")
        # Local DP (client/privacy.py): the delta is clipped and noised as it is cast.
        personal = self.state_dir / "personal"
        stage = install_stage(self.exp, self.stream, self.backend.read_delta, personal, plan.round)
        metrics.update(stage)
        if self._masked is not None:  # the sites clip (and noise) under secure aggregation
            # Distributed noise is shared among the threshold's sites, the fewest a
            # round unmasks with: the sum carries at least the whole noise however
            # many more inputs it has.
            masking = SiteStage.for_experiment(
                self.exp,
                plan.round,
                self._masked.roster.threshold,
                site_seed(personal, plan.round),
            )
            if masking is not None:
                masking.prepare(
                    delta_pieces(self.stream.pieces, self.backend.read_delta, self.stream.numel)
                )
                self.stream.delta_stage = masking.apply
        chunk, before_meta = self._delta_chunks(plan.round, fmt)
        return self.spool.start(
            plan.round,
            fmt,
            chunk,
            global_sha256=global_id(plan).hex(),
            num_samples=result.num_samples,
            num_episodes=result.num_episodes,
            metrics=metrics,
            threads=ENCODE_THREADS,
            before_meta=before_meta,
        )

    def _delta_chunks(
        self, round: int, fmt: StreamFormat
    ) -> tuple[Callable[[int], memoryview], Callable[[], None] | None]:
        """What casts chunk ``seq`` of round ``round``'s delta for the wire, and what
        records the codec's residual once the last one is cast (None: nothing to)."""
        t = self.exp.transfer
        masked = self._masked
        if masked is not None and masked.roster.round == round:
            return lambda seq: masked.chunk(self.stream, seq, fmt.chunk_size), None
        codec = t.codec("delta")
        if codec is None:
            return self.stream.delta_chunk, None
        if not codec.error_feedback:
            return (
                lambda seq: self.stream.coded_delta_chunk(seq, codec, fmt.chunk_size, None, None),
                None,
            )
        store = ResidualStore(self.spool.dir, codec, self.stream.numel, t.chunk_size_bytes)
        entry, base, out, path = store.begin(round)
        if entry is not None:
            log.debug("residual.loaded", round=entry["round"])
        return (
            lambda seq: self.stream.coded_delta_chunk(seq, codec, fmt.chunk_size, base, out),
            lambda: store.commit(round, entry, out, path),
        )

    def _heartbeats(self, round: int) -> None:
        interval = max(0.5, self.session.heartbeat_s if self.session else 10.0)
        while not self._hb_stop.wait(interval):
            try:
                self.transport.heartbeat(
                    pb.HeartbeatRequest(
                        site_id=self.site_id,
                        session_token=self.token,
                        round=round,
                        state="training",
                    )
                )
            except TransportError as err:
                log.debug("heartbeat.failed", code=err.code)

    def _upload_delta(self, sp: DeltaSource, start_seq: int) -> bool:
        """Upload (the rest of) a delta; True when the server counted it."""
        stats = TransferStats()
        tries = {"n": 0}

        def attempt() -> pb.UploadResponse | None:
            seq = start_seq
            if tries["n"]:  # a retry: ask the server where this upload stands
                w = self._wait_round(sp.round - 1, 10.0)
                if w.action == pb.ROUND_ACTION_DONE or (
                    w.action == pb.ROUND_ACTION_TRAIN and w.plan.round != sp.round
                ):
                    return None  # the round went on without us
                # TRAIN: resume where the server stands. WAIT: the round is not (re)opened
                # yet, or our upload is already in; sending from 0 gets a clear answer.
                seq = w.plan.upload_committed_chunks if w.action == pb.ROUND_ACTION_TRAIN else 0
                log.info("upload.resume", from_chunk=seq, reason="retry")
            tries["n"] += 1
            return self._send_delta(sp, seq, stats)

        t0 = time.perf_counter()
        try:
            resp = self._call("upload", attempt)
        except SiteRefused as err:
            if err.reason == "round_closed":  # a straggler: the round went on without us
                self._count("up", stats)
                log.warning("upload.late", error=str(err))
                return False
            raise
        self._count("up", stats)
        log.info(
            "upload.done",
            wire_bytes=stats.wire_bytes,
            raw_bytes=stats.raw_bytes,
            duplicate=bool(resp and resp.duplicate),
            committed=resp is not None,
            seconds=round(time.perf_counter() - t0, 3),
        )
        return resp is not None

    def _send_delta(self, sp: DeltaSource, seq: int, stats: TransferStats) -> pb.UploadResponse:
        """One upload stream of ``sp`` from chunk ``seq``; raises unless it committed."""
        t = self.exp.transfer
        fmt = scope_format(t, self.manifest, "delta")
        # While the delta is still being cast its digest is not known: the open goes
        # without it and the trailer carries it.
        known = sp.digest_now()
        try:
            resp = upload(
                self.transport,
                site_id=self.site_id,
                token=self.token,
                round=sp.round,
                kind="delta",
                raw=lambda seq: sp.read_chunk(fmt, seq),
                sha256=known if known is not None else sp.digest,
                fmt=fmt,
                level=t.zstd_level,
                start_seq=seq,
                num_samples=sp.num_samples,
                num_episodes=sp.num_episodes,
                metrics=sp.metrics,
                stats=stats,
                on_sent=lambda: self._poll_ahead(sp.round),
                codec=t.codec("delta"),
                secagg=(
                    self._masked.dealt()
                    if self._masked is not None and self._masked.roster.round == sp.round
                    else None
                ),
            )
        except TransportError:
            sp.raise_failure()  # the delta's cast failed under the stream: that error
            raise
        if not resp.committed:
            raise StreamError("stream_incomplete", "upload not committed; resuming")
        return resp
