"""The federation: its sites, their upload sessions and the round state. No gRPC in here.

Phases: BOOTSTRAP (no global model yet: one site uploads its initial scope, every other
site's initial digest must match it), TRAINING (rounds open, collect uploads, close,
aggregate, checkpoint), DONE. Federation owns the round state (``server/rounds.py``) and
the one condition variable that guards it, the site registry and the sessions: request
handlers (gRPC threads) and the coordinator thread (``server/coordinator.py``) read and
change them only through the methods below, which take the condition themselves. The
coordinator alone mutates the master, outside the lock, while no round is accepting
uploads: ``writable_model`` is where that is enforced.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common import plugins
from dvla.common.atomic import write_json_atomic
from dvla.common.codec import StreamFormat
from dvla.common.config import LEGACY_CHUNK_SIZE_BYTES, ExperimentConfig
from dvla.common.direct_io import aligned_empty, aligned_zeros
from dvla.common.partition import PartitionManifest
from dvla.common.round_config import check_round_config
from dvla.common.shard import ShardDeclaration, ShardMismatch, check_shard
from dvla.common.state_layout import StateLayout, round_dirs
from dvla.common.streams import StreamKind, scope_format
from dvla.common.tensors import Manifest, preload_fast_kernels
from dvla.server.broadcast import BroadcastImage, start_broadcast
from dvla.server.checkpoint import CheckpointStore
from dvla.server.feature_stats import (
    FeatureStatsStore,
    SiteFeatureStats,
    needs_statistics,
    pools_statistics,
)
from dvla.server.metrics import ServerMetrics
from dvla.server.privacy import build_privacy
from dvla.server.roundlog import RoundLog
from dvla.server.rounds import (
    Bootstrap,
    ClosedRound,
    GlobalModel,
    Plan,
    Recovered,
    RoundState,
)
from dvla.server.sampling import Draw, draw_round, reopened_draw
from dvla.server.scope import ExpectedScope, expected_scope
from dvla.server.secagg import LIE, SecAggLie, SecAggRounds, Unmasking, check_secagg_key
from dvla.server.sites import (
    FederationError,
    SiteRegistry,
    check_initial,
    check_manifest,
    check_plugins,
)
from dvla.server.strategies import build_strategy
from dvla.server.strategy import StrategyContext
from dvla.server.upload_rules import check_upload_open
from dvla.server.uploads import (
    OpenUploads,
    UploadRecord,
    UploadSession,
    load_records,
    resume_sessions,
    write_record,
)
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.server")


def _chunking_hint(exp: ExperimentConfig, meta: dict[str, Any]) -> str:
    """What to add to a checkpoint's initial-digest mismatch when the chunking may be why:
    the initial digest is taken chunk by chunk, so a checkpoint cut otherwise than the
    experiment would be refused as if its weights differed. A checkpoint records its
    chunk size; one from before it did was cut in 4 MiB unless its experiment said."""
    t = exp.transfer
    was, when = meta.get("chunk_size_bytes"), ""
    if was is None:
        if not t._chunk_sized:  # cut as the experiment file says, as before
            return ""
        was, when = LEGACY_CHUNK_SIZE_BYTES, "by an earlier version, "
    if was == t.chunk_size_bytes:
        return ""
    uses = (
        f"this experiment, which sets none, gets {t.chunk_size_bytes} from its "
        f"{exp.num_clients} sites"
        if t._chunk_sized
        else f"this experiment sets {t.chunk_size_bytes}"
    )
    return (
        f" (or its streams were cut otherwise: it was written {when}with "
        f"transfer.chunk_size_bytes {was}; {uses}: set transfer.chunk_size_bytes: {was} to "
        "resume it)"
    )


class Federation:
    def __init__(
        self,
        exp: ExperimentConfig,
        state_dir: Path,
        metrics: ServerMetrics,
        clock: Callable[[], float] = time.monotonic,
        scope: ExpectedScope | None = None,
        partition: PartitionManifest | None = None,
    ) -> None:
        self.exp = exp
        # The split the experiment gives each site (served by GetExperiment, checked at
        # registration); None without a dataset split (numpy backend, scheme site_owned).
        self.partition = partition
        # Known before any site registers (server/scope.py); raises ScopeUnknown.
        self.scope = scope if scope is not None else expected_scope(exp)
        self.state_dir = state_dir
        self.layout = StateLayout(state_dir)
        self.metrics = metrics
        self.clock = clock
        self.sites = SiteRegistry(exp.server.lease_s)
        self.store = CheckpointStore(self.layout.checkpoints, exp.server.keep_checkpoints)
        self.store.drop_partial()
        self.strategy = build_strategy(exp.fl.strategy, StrategyContext(exp.num_clients))
        # Differential privacy wraps the strategy (server/privacy.py); None without it.
        self.privacy = build_privacy(exp, self.strategy, state_dir)
        if self.privacy is not None:
            self.strategy = self.privacy
        # Why the run ended before fl.rounds (the privacy budget), once it has.
        self.stopped_early: str | None = None
        # What computed each round, in every rounds.jsonl row: the strategy, policy and
        # codec plugins' distributions and versions. The runtime only carries messages
        # (the local/Flower/NVFlare rows are identical); the run directory's
        # plugins.json names it.
        self.plugins = plugins.used_records(exp, runtime=False)
        self.roundlog = RoundLog(self.layout)
        # The sites' feature statistics, and the pooled normalizer of site-owned data.
        self.feature_stats = FeatureStatsStore(self.layout.stats)
        self._pools = pools_statistics(exp)
        # Secure aggregation's keys, rosters and unmasking (server/secagg.py); None: off.
        sa_cfg = exp.privacy.secure_aggregation
        self.secagg = (
            SecAggRounds(exp.config_hash(), sa_cfg.threshold, sa_cfg.max_abs)
            if sa_cfg is not None
            else None
        )
        # Everything below is guarded by _cond.
        self._cond = threading.Condition()
        self._state = RoundState()
        self._shards: dict[str, ShardDeclaration] = {}  # as each site declared it
        self._sessions = OpenUploads()
        self._stopping = False
        # The full disk a request met (``halt``): the server stops on it with exit 6.
        self.halted: OSError | None = None
        self.halted_at: float | None = None  # on self.clock
        # A restarted server knows no leases: every site gets lease_s from the start to
        # come back before a round counts it as lost.
        self.started_at = clock()
        # Sites the state directory names (its rounds, the round it recovers): a
        # restarted server that completes the last round from its spool before any of
        # them reconnects still waits, server.done_grace_s at most, to tell them it is
        # done, instead of exiting under them (they would retry until their budget ran
        # out and exit 5, which systemd restarts for ever).
        self._known: set[str] = set()
        self._restore()

    # ------------------------------------------------------------------ state
    @property
    def total_rounds(self) -> int:
        return self.exp.fl.rounds

    @property
    def completed(self) -> int:
        """Rounds folded and checkpointed (read without the lock: one int)."""
        return self._state.completed

    @property
    def folded(self) -> int:
        """Rounds folded into the master; the last may still be being checkpointed."""
        return self._state.folded

    @property
    def done(self) -> bool:
        return self._state.completed >= self.total_rounds or self.stopped_early is not None

    @property
    def master(self) -> np.ndarray | None:
        """The float32 master as of now, for tests and tools (None before the initial
        scope arrives); only the coordinator changes it."""
        model = self._state.model
        return model.master if model is not None else None

    @property
    def bootstrap_site(self) -> str | None:
        """The site asked for the initial scope while the federation has none."""
        with self._cond:
            b = self._state.bootstrap
            return b.site_id if b is not None else None

    def _restore(self) -> None:
        ckpt = self.store.load()
        if ckpt is None:
            return
        if ckpt.meta.get("config_sha256") not in (None, self.exp.config_hash()):
            log.warning("resume.config_changed", checkpoint_round=ckpt.round)
        initial = str(ckpt.meta["initial_sha256"])
        self.scope.check_restored(ckpt.manifest, initial, _chunking_hint(self.exp, ckpt.meta))
        state = self._fresh_state(ckpt.master, ckpt.strategy_state)
        self._state.model = GlobalModel(ckpt.manifest, ckpt.master, state, initial)
        preload_fast_kernels(ckpt.manifest.numel)
        self._state.completed = self._state.folded = int(ckpt.meta["completed_rounds"])
        self.strategy.load_scalar_state(ckpt.meta.get("strategy_scalars", {}))
        self.roundlog.reconcile(self.completed, ckpt.meta.get("round_metrics"))
        self._known = _sites_of(self.roundlog.read())
        self.metrics.round.set(self.completed)
        self._drop_stale_uploads()
        log.info("resume.loaded", completed_rounds=self.completed, num_params=ckpt.manifest.numel)

    def _drop_stale_uploads(self) -> None:
        """Spools of rounds already checkpointed (a crash between checkpoint and clean-up)."""
        for number, d in round_dirs(self.layout.uploads):
            if number <= self.completed:
                shutil.rmtree(d, ignore_errors=True)

    def _fresh_state(
        self, master: np.ndarray, loaded: dict[str, np.ndarray]
    ) -> dict[str, np.ndarray]:
        out = {}
        for name in self.strategy.state_names:
            a = loaded.get(name)
            if a is None or a.shape != master.shape:
                a = aligned_zeros(master.shape, np.float32)
            out[name] = a
        return out

    def stream_format(self, kind: StreamKind) -> StreamFormat:
        """The format of the scope's ``kind`` stream (the scope is known: seeded, or being
        seeded by the bootstrap site)."""
        with self._cond:
            manifest, _ = self._state.scope()
        assert manifest is not None, "no scope yet: nobody has registered"
        return scope_format(self.exp.transfer, manifest, kind)

    # ------------------------------------------------------------------ site API
    def register(
        self,
        site_id: str,
        manifest: Manifest,
        initial_sha256: str,
        software_version: str,
        backend: str,
        supports_proximal: bool,
        num_train_samples: int,
        shard: ShardDeclaration | None = None,
        plugins: list[dict[str, str]] | None = None,
        stats: SiteFeatureStats | None = None,
        secagg_public_key: bytes = b"",
    ) -> dict[str, Any]:
        now = self.clock()
        check_plugins(self.plugins, plugins or [], site_id)
        if self.secagg is not None:
            check_secagg_key(site_id, secagg_public_key)
        try:
            check_shard(self.exp, self.partition, site_id, shard)
        except ShardMismatch as err:
            raise FederationError("FAILED_PRECONDITION", err.reason, str(err)) from None
        self._check_stats(site_id, stats)
        if self._state.model is None:  # held to the experiment's scope: wait for its digest
            self.scope.wait_initial()  # outside the lock (bounded; server/pending_digest.py)
        with self._cond:
            st = self._state
            # FedProx's mu is the same every round: the next round's tells.
            mu = self.strategy.configure_round(st.folded + 1).get("proximal_mu", 0.0)
            if float(mu) > 0 and not supports_proximal:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "proximal_unsupported",
                    f"site {site_id!r} is refused: the experiment uses {self.strategy.name} "
                    f"(mu={mu}) and backend {backend!r} cannot add "
                    "the proximal term to its local loss",
                )
            expected, expected_sha = st.scope()
            if expected is None:
                self.scope.check(manifest, initial_sha256, site_id)  # before anyone seeded it
            else:
                check_manifest(expected, manifest, site_id)
            if expected_sha:
                check_initial(expected_sha, initial_sha256, site_id, "the federation's")
            # Every check above ran before this line: a refused registration changes nothing.
            site = self.sites.register(
                site_id,
                now,
                software_version=software_version,
                backend=backend,
                supports_proximal=supports_proximal,
                num_train_samples=num_train_samples,
            )
            if shard is not None:
                self._shards[site_id] = shard
            if stats is not None:
                self.feature_stats.put(site_id, stats.raw)
            if self.secagg is not None:
                self.secagg.keys[site_id] = secagg_public_key
            upload_initial = False
            if st.model is None and st.bootstrap is None and self.scope.may_bootstrap(site_id):
                st.bootstrap = Bootstrap(manifest, initial_sha256, site_id)
                upload_initial = True
                preload_fast_kernels(manifest.numel)  # before the first round's broadcast
            self._update_active(now)
            self._cond.notify_all()
            log.info(
                "site.registered",
                site=site_id,
                backend=backend,
                version=software_version,
                upload_initial=upload_initial,
            )
            return {
                "token": site.token,
                "upload_initial": upload_initial,
                "completed_rounds": st.completed,
            }

    def _check_stats(self, site_id: str, stats: SiteFeatureStats | None) -> None:
        """A site of a pooled normalizer must send its statistics, of the features the
        experiment states, in their shapes."""
        if stats is None:
            if needs_statistics(self.exp):
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "stats_missing",
                    f"site {site_id!r} is refused: data.normalization is pooled and the "
                    "sites own their data, so each site must send its feature statistics "
                    "at registration, and it sent none; upgrade the site's dvla",
                )
            return
        for name, shape in (self.exp.data.features or {}).items():
            got = stats.summaries.get(name)
            if got is not None and tuple(got.shape) != tuple(shape):
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "stats_mismatch",
                    f"site {site_id!r} is refused: its statistics of {name} have shape "
                    f"{list(got.shape)}, data.features says {list(shape)}",
                )

    def _update_active(self, now: float) -> None:
        self.metrics.active_sites.set(len(self.sites.live(now)))

    def wait_round(
        self, site_id: str, token: str, after_round: int, max_wait_s: float
    ) -> tuple[str, Plan | None]:
        deadline = self.clock() + max(0.0, min(max_wait_s, 60.0))
        with self._cond:
            while True:
                now = self.clock()
                site = self.sites.auth(site_id, token, now)
                action, plan = self._next_action(site_id, after_round, now)
                if action == "DONE":
                    site.told_done = True
                    self._cond.notify_all()
                if action != "WAIT" or now >= deadline or self._stopping:
                    return action, plan
                # Wake within the lease: a site held in a long poll is alive, and the
                # auth() above renews its lease.
                self._cond.wait(timeout=min(deadline - now, self.sites.lease_s / 4))

    def _next_action(self, site_id: str, after_round: int, now: float) -> tuple[str, Plan | None]:
        st = self._state
        if self.done:
            return "DONE", None
        if st.model is None:
            b = st.bootstrap
            if (
                b is not None
                and not self.sites.is_live(b.site_id, now)
                and self.scope.may_bootstrap(site_id)
            ):
                # The bootstrap site went away; with a known scope any site may seed it
                # (its upload must match the expected digest), else only the named one.
                b.site_id = site_id
            if b is not None and b.site_id == site_id:
                return "UPLOAD_INITIAL", None
            return "WAIT", None
        u = self.secagg.unmasking if self.secagg is not None else None
        if u is not None and u.request_for(site_id) is not None:
            return "UNMASK", None
        r = st.open
        if (
            r is None
            or r.closing
            or site_id not in r.selected
            or site_id in r.uploads
            or after_round >= r.number
        ):
            return "WAIT", None
        sess = self._sessions.get(site_id, r.number, "delta")
        return "TRAIN", Plan(
            r.number,
            self.exp.fl.local_steps,
            r.config,
            max(0.0, r.deadline - now),
            b"",
            sess.committed_chunks if sess else 0,
            r.broadcast.identity,
            (self.feature_stats.pooled or b"") if self._pools else b"",
            self.secagg.rosters.get(r.number) if self.secagg is not None else None,
        )

    @property
    def expected_tensors(self) -> int | None:
        """How many tensors a registrant's manifest must list, when that is known: a
        manifest of another length is refused before it is parsed (read without the lock:
        set once)."""
        model = self._state.model
        if model is not None:
            return len(model.manifest)
        return self.scope.num_tensors

    def authenticate(self, site_id: str, token: str) -> None:
        """Raise unless ``token`` is the live session of ``site_id`` (renews its lease)."""
        with self._cond:
            self.sites.auth(site_id, token, self.clock())

    def wait_open(
        self,
        round: int,
        wait_s: float,
        alive: Callable[[], bool],
        waiting: Callable[[], None],
    ) -> None:
        """Return once round ``round`` is open, or cannot open for this wait: a later
        round is, the experiment is done or stopping, ``alive()`` turned false (the stream
        was cancelled or replaced), or ``wait_s`` (at most 60 s) passed. The download
        that follows then streams the round or refuses with its reason. ``waiting`` is
        called about every half second."""
        deadline = self.clock() + max(0.0, min(wait_s, 60.0))
        with self._cond:
            while not (self._stopping or self.done) and alive():
                r = self._state.open
                now = self.clock()
                if (r is not None and r.number >= round) or self.folded >= round:
                    return
                if now >= deadline:
                    return
                waiting()
                self._cond.wait(timeout=min(deadline - now, 0.5))

    def download(self, site_id: str, token: str, round: int) -> BroadcastImage:
        with self._cond:
            self.sites.auth(site_id, token, self.clock())
            return self._state.broadcast_for(site_id, round)

    def count_download(self, round: int, raw: int, wire: int) -> None:
        with self._cond:
            self.metrics.transfer_bytes.labels(direction="down", encoding="raw").inc(raw)
            self.metrics.transfer_bytes.labels(direction="down", encoding="wire").inc(wire)
            self._state.count_download(round, raw, wire)

    def touch(self, site_id: str) -> None:
        """Renew a site's lease while its transfer makes progress (no lock: one float)."""
        site = self.sites.sites.get(site_id)
        if site is not None:
            site.last_seen = self.clock()

    def accepting(self, round: int) -> bool:
        """Whether uploads for ``round`` can still count (read without the lock: a hint;
        commit_upload decides under it)."""
        return self._state.accepting(round)

    def heartbeat(self, site_id: str, token: str, round: int) -> bool:
        with self._cond:
            now = self.clock()
            self.sites.auth(site_id, token, now)
            self._update_active(now)
            return self._state.accepting(round)

    def uploaded(self, round: int) -> set[str]:
        """Sites whose upload the open round ``round`` counts (empty for another round)."""
        with self._cond:
            r = self._state.open
            return set(r.uploads) if r is not None and r.number == round else set()

    # ------------------------------------------------------------------ uploads
    def open_upload(
        self,
        site_id: str,
        token: str,
        round: int,
        kind: str,
        fmt: StreamFormat,
        wire_dtype: str,
        sha256: bytes,
        start_seq: int,
        dealt: pb.SecAggDealt | None = None,
    ) -> tuple[UploadSession | None, UploadRecord | None]:
        """The session to feed chunks to, or (None, record) for a replay of a committed one."""
        with self._cond:
            self.sites.auth(site_id, token, self.clock())
            if self.secagg is not None and kind == "delta":
                try:
                    self.secagg.check_open(round, site_id, dealt or pb.SecAggDealt())
                except ValueError as err:
                    raise FederationError(
                        "INVALID_ARGUMENT", "secagg_dealt", f"round {round}'s upload: {err}"
                    ) from None
            committed = check_upload_open(
                self._state, self.exp.transfer, site_id, round, kind, fmt, wire_dtype, sha256
            )
            if committed is not None:
                return None, committed
            directory = self.layout.round_uploads(round)
            sess = self._sessions.open(
                directory,
                site_id,
                round,
                kind,
                fmt,
                sha256,
                wire_dtype,
                start_seq,
                codec=self.exp.transfer.codec("delta") if kind == "delta" else None,
            )
            return sess, None

    def commit_upload(
        self, sess: UploadSession, record: UploadRecord, dealt: pb.SecAggDealt | None = None
    ) -> None:
        with self._cond:
            self._sessions.discard(sess)
            sess.forget()
            gone = self.sites.revoked.get(record.site_id)
            if gone is not None:  # revoked while its stream ran: nothing of it counts
                record.path.unlink(missing_ok=True)
                raise FederationError(gone.code, gone.reason, str(gone))
            if record.kind == "delta" and not self._state.accepting(record.round):
                record.path.unlink(missing_ok=True)
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "round_closed",
                    f"round {record.round} is closed; late uploads are dropped",
                )
            if self.secagg is not None and record.kind == "delta" and dealt is not None:
                self.secagg.keep_dealt(record.round, record.site_id, dealt, sess.directory)
            write_record(sess.directory, record)
            self.metrics.updates_committed.labels(kind=record.kind).inc()
            self.metrics.transfer_bytes.labels(direction="up", encoding="raw").inc(record.raw_bytes)
            self.metrics.transfer_bytes.labels(direction="up", encoding="wire").inc(
                record.wire_bytes
            )
            if record.kind == "initial":
                self._adopt_initial(record)
            else:
                self._state.add_upload(record)
            log.info(
                "upload.committed",
                site=record.site_id,
                round=record.round,
                kind=record.kind,
                num_samples=record.num_samples,
                wire_bytes=record.wire_bytes,
            )
            self._cond.notify_all()

    def _adopt_initial(self, record: UploadRecord) -> None:
        master = aligned_empty(record.raw_bytes // 4, np.float32)  # O_DIRECT checkpoints
        with open(record.path, "rb", buffering=0) as f:
            f.readinto(memoryview(master).cast("B"))
        self._state.adopt_initial(master, self._fresh_state(master, {}), record.sha256)

    # ------------------------------------------------------------------ secure aggregation
    def _secagg_weights(self, sites: frozenset[str] | set[str]) -> dict[str, float]:
        """The drawn sites' aggregation weights, summing to 1: uniform under central DP (the
        sensitivity of the mean is the clip norm / K), else each one's registered shard
        in frames or episodes (data.weighting), as FedAvg weights them."""
        if self.exp.privacy.central:
            return {s: 1.0 / len(sites) for s in sites}
        episodes = self.exp.data.weighting == "episodes"
        raw = {}
        for s in sites:
            shard = self._shards.get(s)
            site = self.sites.sites.get(s)
            if shard is not None:
                n = shard.num_episodes if episodes else shard.num_frames
            else:
                n = site.num_train_samples if site is not None else 1
            raw[s] = float(max(1, n))
        total = sum(raw.values())
        return {s: v / total for s, v in raw.items()}

    def unmask_request(self, site_id: str) -> pb.UnmaskRequest | None:
        with self._cond:
            u = self.secagg.unmasking if self.secagg is not None else None
            return u.request_for(site_id) if u is not None else None

    def begin_unmask(self, number: int, inputs: list[str]) -> Unmasking:
        """Ask round ``number``'s input sites for their reveals (UnmaskFailed: it has no
        record of what one dealt)."""
        assert self.secagg is not None
        with self._cond:
            self.secagg.load_roster(number, self.layout.round_uploads(number))
            u = self.secagg.begin(number, inputs, self.layout.round_uploads(number), self.clock())
            self._cond.notify_all()
        log.info("secagg.unmask_started", round=number, inputs=u.inputs, dropped=u.dropped)
        return u

    def wait_unmasked(self, u: Unmasking, timeout_s: float) -> bool:
        """Until every input site answered, or is lost, or ``timeout_s`` passed."""
        return self._wait(lambda: all(self._site_lost(s) for s in u.pending()), timeout_s)

    def end_unmask(self, number: int) -> None:
        assert self.secagg is not None
        with self._cond:
            self.secagg.end(number)

    def unmask(self, site_id: str, token: str, reply: pb.UnmaskReply) -> None:
        """Keep a site's reveals; a reveal that breaks its commitment puts the site out."""
        with self._cond:
            self.sites.auth(site_id, token, self.clock())
            u = self.secagg.unmasking if self.secagg is not None else None
            if u is None or u.roster.round != reply.round:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "not_unmasking",
                    f"round {reply.round} is not being unmasked"
                    + (f" (round {u.roster.round} is)" if u is not None else ""),
                )
            try:
                u.accept(site_id, reply)
            except SecAggLie as err:
                u.liars[site_id] = str(err)
                refusal = FederationError(
                    "PERMISSION_DENIED",
                    LIE,
                    f"site {site_id!r} is refused: at round {reply.round}'s unmasking {err}",
                )
                log.error("secagg.lie", site=site_id, round=reply.round, detail=str(err))
                self._cond.notify_all()
            except ValueError as err:
                raise FederationError("INVALID_ARGUMENT", "secagg_reply", str(err)) from None
            else:
                log.info("secagg.revealed", site=site_id, round=reply.round)
                self._cond.notify_all()
                return
        self.revoke(site_id, refusal)
        raise refusal

    def drop_session(self, sess: UploadSession) -> None:
        with self._cond:
            sess.abort()
            self._sessions.discard(sess)

    def revoke(self, site_id: str, err: FederationError) -> None:
        """Put ``site_id`` out of the federation: its session ends, its requests are
        answered ``err``, and the open round counts it lost, as a site whose lease ran
        out (``_site_lost``): the round closes by quorum without it."""
        with self._cond:
            had_session = self.sites.revoke(site_id, err)
            self._update_active(self.clock())
            self._cond.notify_all()  # its long polls answer; the round may close now
        log.warning("site.revoked", site=site_id, reason=err.reason, had_session=had_session)

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()

    def halt(self, err: OSError) -> None:
        """Stop for good on ``err``, a full disk met while serving a request (the
        coordinator's own writes raise theirs): the coordinator wakes and returns, and
        the server exits 6 on the first such error (server/main.py)."""
        with self._cond:
            if self.halted is None:
                self.halted = err
                self.halted_at = self.clock()
                log.error("server.disk_full", error=str(err), path=err.filename)
            self._stopping = True
            self._cond.notify_all()

    def linger_after_halt(
        self, linger_s: float, sleep: Callable[[float], None] = time.sleep
    ) -> None:
        """Wait until ``linger_s`` have passed since the halt (none: return now), for the
        refusal that halted to reach its site before the server closes its connection.

        An upload is refused while the site still streams its chunks. A socket closed
        with those chunks unread answers them with a TCP reset, and the reset discards
        the refusal the site had not read yet: the site would hear "Stream removed"
        instead of why. Keeping the connection open a moment lets gRPC read and drop the
        rest (what HTTP servers call a lingering close)."""
        if self.halted_at is None:
            return
        left = self.halted_at + linger_s - self.clock()
        if left > 0:
            sleep(left)

    # ------------------------------------------------------------------ coordinator API
    # The coordinator drives the rounds through these; it never takes the condition.
    def _wait(self, ready: Callable[[], bool], timeout_s: float | None = None) -> bool:
        """Wait on the condition until ready() (called under it) or stop; True when ready."""
        end = None if timeout_s is None else self.clock() + timeout_s
        with self._cond:
            while not self._stopping:
                if ready():
                    return True
                wait = 1.0 if end is None else min(1.0, end - self.clock())
                if wait <= 0:
                    return False
                # 1 s cap: leases and deadlines advance with the clock, not notifications.
                self._cond.wait(timeout=wait)
        return False

    def wait_global(self) -> bool:
        """Until the federation has its global model (False: stopped first)."""
        return self._wait(lambda: self._state.model is not None)

    def wait_sites(self, carried: bool) -> bool:
        """Until fl.min_sites sites are live (server/sampling.py), or at once when a round
        has carried uploads."""
        need = self.exp.min_sites
        return self._wait(lambda: carried or len(self.sites.live(self.clock())) >= need)

    def wait_closable(self) -> bool:
        """Until the open round may close (False: stopped first)."""
        return self._wait(
            lambda: self._state.closable(self.clock(), self.exp.fl.round_timeout_s, self._site_lost)
        )

    def wait_checkpointed(self, number: int, timeout_s: float) -> bool:
        """Until round ``number`` is checkpointed (it is written while the next round
        runs), or ``timeout_s``; True when it is."""
        return self._wait(lambda: self._state.completed >= number, timeout_s)

    def wait_told_done(self, timeout_s: float) -> bool:
        """Until every live site, and every site the state directory names, has been
        told the experiment is done, or ``timeout_s``."""
        told = self._wait(self._all_told_done, timeout_s)
        if told or timeout_s <= 0:  # done_grace_s 0: the operator waits for nobody
            return told
        with self._cond:
            untold = sorted(
                s
                for s in self._known | self.sites.sites.keys()
                if s not in self.sites.revoked
                and not (s in self.sites.sites and self.sites.sites[s].told_done)
            )
        log.warning("experiment.done_untold", sites=untold, done_grace_s=timeout_s)
        return False

    def live_sites(self) -> int:
        with self._cond:
            return len(self.sites.live(self.clock()))

    def _site_lost(self, site_id: str) -> bool:
        """A round stops waiting for a site once its lease ran out (and the server has run
        a lease's length: after a restart, sites need that long to reconnect)."""
        now = self.clock()
        if site_id in self.sites.revoked:
            return True  # put out (a revoked certificate): it is not coming back
        return not self.sites.is_live(site_id, now) and now - self.started_at > self.sites.lease_s

    def _all_told_done(self) -> bool:
        now = self.clock()
        if any(s not in self.sites.sites for s in self._known - self.sites.revoked.keys()):
            return False  # named by the state directory, not back since the restart
        return all(
            s.told_done
            for s in self.sites.sites.values()
            if now - s.last_seen <= self.sites.lease_s
        )

    def recover_round(self, number: int) -> Recovered:
        """What round ``number`` left before a server restart: its committed uploads, the
        sites it was opened with, and its unfinished deltas, whose sites carry on from
        the next chunk the spool holds (the round plan says which)."""
        d = self.layout.round_uploads(number)
        # The digest's chunking is the delta stream's (a codec's chunks hold whole records).
        carried = load_records(d, "delta", self.stream_format("delta").chunk_size)
        found = resume_sessions(
            d,
            "delta",
            self.stream_format("delta"),
            set(carried),
            codec=self.exp.transfer.codec("delta"),
        )
        draw = None
        # OSError: the round never opened; the others: a selection a machine crash tore.
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            saved = json.loads(self.layout.selection(number).read_text())
            draw = reopened_draw(self.exp, saved, carried)
        with self._cond:
            for sess in found.values():
                self._sessions.carry(sess)
            self._known.update(carried, found, draw.sites if draw is not None else ())
        return Recovered(carried, draw)

    def open_round(
        self, number: int, broadcast: BroadcastImage, broadcast_s: float, rec: Recovered
    ) -> Draw:
        """Open round ``number`` on ``broadcast``; return its draw: the sites it trains
        on, drawn from the live ones (server/sampling.py).

        A round reopened after a restart keeps the sites it was opened with; its
        selection is persisted when it opens for that reason. The strategy's
        configuration of the round is checked here: a key no site knows stops the
        server instead of being ignored by every site."""
        config = check_round_config(
            self.strategy.configure_round(number), self.exp.fl.strategy.name
        )
        with self._cond:
            now = self.clock()
            draw = rec.draw or draw_round(self.exp, number, self.sites.live(now), rec.carried)
            # Not fsynced: this write is under the lock and on the round's critical path,
            # where an fsync waits behind the checkpoint being written. A process crash
            # keeps it; a machine crash may lose it or leave it empty, and the restarted
            # server then selects the round's sites again (recover_round reads an
            # unreadable selection as none).
            write_json_atomic(self.layout.selection(number), draw.record(), durable=False)
            if self.secagg is not None:
                self.secagg.roster(
                    number, self._secagg_weights(draw.sites), self.layout.round_uploads(number)
                )
            if self._pools and self.feature_stats.pooled is None:
                # Once, from every site that has sent statistics: fixed for the whole run.
                sent = self.feature_stats.site_ids()
                if sent:
                    self.feature_stats.pool(sent)
            self._state.open_round(
                number,
                draw,
                now,
                self.exp.fl.round_timeout_s,
                broadcast,
                config,
                rec.carried,
                broadcast_s,
            )
            self.metrics.round.set(number)
            self.metrics.selected_sites.set(len(draw.sites))
            self._cond.notify_all()
        return draw

    def close_round(self) -> ClosedRound:
        """Stop the open round accepting uploads; what it collected, in site order."""
        with self._cond:
            closed = self._state.close(self._shards)
        # No round waits on a site now: the "selected site gone" alert compares this with
        # the active sites, and sites may leave once the experiment is done.
        self.metrics.selected_sites.set(0)
        return closed

    def writable_model(self) -> GlobalModel:
        """The global model, for the coordinator to fold a closed round into and to
        checkpoint outside the lock. Refused while a round accepts uploads: the one
        place the master's invariant is enforced (RoundState.writable_model)."""
        with self._cond:
            return self._state.writable_model()

    def fold_round(self, number: int) -> None:
        """Round ``number`` is folded into the master; the next round may open while its
        checkpoint is written (``complete_round`` says when it is on disk)."""
        with self._cond:
            self._state.fold(number)
            self._cond.notify_all()

    def stop_early(self, reason: str) -> None:
        """End the run before fl.rounds, its rounds so far kept (the privacy budget
        would not pay for the next): ``done`` from here on, and the sites are told so."""
        with self._cond:
            self.stopped_early = reason
            write_json_atomic(
                self.layout.stopped_early, {"completed_rounds": self.completed, "reason": reason}
            )
            self._cond.notify_all()

    def complete_round(self, number: int, round_metrics: dict[str, Any] | None) -> None:
        """Round ``number`` is checkpointed (0: the initial global): record it, close it."""
        with self._cond:
            self._state.complete(number)
            if round_metrics is not None:
                self.roundlog.append(round_metrics)
                self.metrics.rounds_completed.inc()
                self.metrics.round_duration.observe(round_metrics.get("duration_s", 0.0))
            self._cond.notify_all()

    def make_broadcast(self, number: int) -> BroadcastImage:
        """Round ``number``'s broadcast of the master, its encode started on a thread of
        its own (it reads the master outside the lock: only the coordinator, which calls
        this, changes the master, and it waits for the encode or cancels it first)."""
        model = self._state.model
        assert model is not None
        return start_broadcast(
            model.master,
            number,
            self.layout.broadcast_frames(number),
            self.stream_format("broadcast"),
            level=self.exp.transfer.zstd_level,
            on_error=lambda _err: self.stop(),  # the coordinator raises it (_end_broadcast)
            codec=self.exp.transfer.codec("broadcast"),
        )

    def drop_round_uploads(self, number: int) -> None:
        """A checkpointed round's spool records and session files."""
        shutil.rmtree(self.layout.round_uploads(number), ignore_errors=True)

    def drop_initial_uploads(self) -> None:
        """Once checkpoint 0 holds the initial global, its fp32 spool (13.4 GB for pi0.5 in
        full) and record are only disk: a restart resumes from the checkpoint."""
        for slot in self.layout.kind_slots("initial"):
            slot.unlink(missing_ok=True)
        self.drop_round_uploads(0)


def _sites_of(rows: list[dict[str, Any]]) -> set[str]:
    """Every site the round log names: those drawn for a round and those folded into it."""
    out: set[str] = set()
    for row in rows:
        drawn = row.get("drawn")
        sites = row.get("sites")
        out.update(s for s in (drawn if isinstance(drawn, list) else ()) if isinstance(s, str))
        out.update(s for s in (sites if isinstance(sites, dict) else ()) if isinstance(s, str))
    return out
