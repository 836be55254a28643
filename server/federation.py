"""The round state machine of the aggregation server. No gRPC in here.

Phases: BOOTSTRAP (no global model yet: one site uploads its initial scope, every other
site's initial digest must match it), TRAINING (rounds open, collect uploads, close,
aggregate, checkpoint), DONE. Request handlers (called from gRPC threads) and the
coordinator thread share one condition variable; the coordinator alone mutates the
master, outside the lock, while no round is accepting uploads.
"""

from __future__ import annotations

import json
import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common.atomic import write_json_atomic
from dvla.common.codec import StreamFormat
from dvla.common.config import ExperimentConfig
from dvla.common.direct_io import aligned_empty, aligned_zeros
from dvla.common.partition import PartitionManifest
from dvla.common.shard import ShardDeclaration, ShardMismatch, check_shard
from dvla.common.streams import StreamKind, scope_format
from dvla.common.tensors import Manifest
from dvla.server.broadcast import BroadcastImage, build_broadcast
from dvla.server.checkpoint import CheckpointStore
from dvla.server.metrics import ServerMetrics
from dvla.server.roundlog import RoundLog
from dvla.server.scope import ExpectedScope, expected_scope
from dvla.server.sites import FederationError, SiteRegistry, check_initial, check_manifest
from dvla.server.strategies import build_strategy
from dvla.server.uploads import UploadRecord, UploadSession, load_records, resume_sessions

log = structlog.get_logger("dvla.server")


@dataclass
class Plan:
    round: int
    local_steps: int
    proximal_mu: float
    deadline_s: float
    global_sha256: bytes
    upload_committed_chunks: int


@dataclass
class OpenRound:
    number: int
    selected: set[str]
    opened_at: float
    deadline: float
    broadcast: BroadcastImage
    uploads: dict[str, UploadRecord] = field(default_factory=dict)
    closing: bool = False
    down_raw: int = 0  # broadcast bytes streamed to sites this round
    down_wire: int = 0
    broadcast_s: float = 0.0  # time to encode the broadcast before the round opened


@dataclass
class Bootstrap:
    manifest: Manifest
    initial_sha256: str
    site_id: str  # the site asked to upload the initial scope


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
        self.shards: dict[str, ShardDeclaration] = {}  # as each site declared it
        # Known before any site registers (server/scope.py); raises ScopeUnknown.
        self.scope = scope if scope is not None else expected_scope(exp)
        self.state_dir = state_dir
        self.metrics = metrics
        self.clock = clock
        self.cond = threading.Condition()
        self.sites = SiteRegistry(exp.server.lease_s)
        self.store = CheckpointStore(state_dir / "checkpoints", exp.server.keep_checkpoints)
        self.store.drop_partial()
        self.strategy = build_strategy(exp.fl.strategy)
        self.roundlog = RoundLog(state_dir)
        self.sessions: dict[tuple[str, int, str], UploadSession] = {}
        self.manifest: Manifest | None = None
        self.master: np.ndarray | None = None
        self.strategy_state: dict[str, np.ndarray] = {}
        self.initial_sha256 = ""
        self.completed = 0
        self.bootstrap: Bootstrap | None = None
        self.round: OpenRound | None = None
        self.stopping = False
        # A restarted server knows no leases: every site gets lease_s from the start to
        # come back before a round counts it as lost.
        self.started_at = clock()
        self._restore()

    # ------------------------------------------------------------------ state
    @property
    def total_rounds(self) -> int:
        return self.exp.fl.rounds

    @property
    def done(self) -> bool:
        return self.completed >= self.total_rounds

    def _restore(self) -> None:
        ckpt = self.store.load()
        if ckpt is None:
            return
        if ckpt.meta.get("config_sha256") not in (None, self.exp.config_hash()):
            log.warning("resume.config_changed", checkpoint_round=ckpt.round)
        self.scope.check_restored(ckpt.manifest, str(ckpt.meta["initial_sha256"]))
        self.manifest, self.master = ckpt.manifest, ckpt.master
        self.initial_sha256 = str(ckpt.meta["initial_sha256"])
        self.completed = int(ckpt.meta["completed_rounds"])
        self.strategy_state = self._fresh_state(ckpt.strategy_state)
        self.strategy.load_scalar_state(ckpt.meta.get("strategy_scalars", {}))
        self.roundlog.reconcile(self.completed, ckpt.meta.get("round_metrics"))
        self.metrics.round.set(self.completed)
        self._drop_stale_uploads()
        log.info("resume.loaded", completed_rounds=self.completed, num_params=self.manifest.numel)

    def _drop_stale_uploads(self) -> None:
        """Spools of rounds already checkpointed (a crash between checkpoint and clean-up)."""
        for d in (self.state_dir / "uploads").glob("round-*"):
            try:
                number = int(d.name.removeprefix("round-"))
            except ValueError:
                continue
            if number <= self.completed:
                shutil.rmtree(d, ignore_errors=True)

    def _fresh_state(self, loaded: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        assert self.master is not None
        out = {}
        for name in self.strategy.state_names:
            a = loaded.get(name)
            if a is None or a.shape != self.master.shape:
                a = aligned_zeros(self.master.shape, np.float32)
            out[name] = a
        return out

    def stream_format(self, kind: StreamKind) -> StreamFormat:
        """The format of the scope's ``kind`` stream (the scope is known: seeded, or being
        seeded by the bootstrap site)."""
        m = self.manifest or (self.bootstrap.manifest if self.bootstrap else None)
        assert m is not None, "no scope yet: nobody has registered"
        return scope_format(self.exp.transfer, m, kind)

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
    ) -> dict[str, Any]:
        now = self.clock()
        try:
            check_shard(self.exp, self.partition, site_id, shard)
        except ShardMismatch as err:
            raise FederationError("FAILED_PRECONDITION", err.reason, str(err)) from None
        with self.cond:
            if self.strategy.proximal_mu() > 0 and not supports_proximal:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "proximal_unsupported",
                    f"site {site_id!r} is refused: the experiment uses {self.strategy.name} "
                    f"(mu={self.strategy.proximal_mu()}) and backend {backend!r} cannot add "
                    "the proximal term to its local loss",
                )
            expected = self.manifest or (self.bootstrap.manifest if self.bootstrap else None)
            expected_sha = self.initial_sha256 or (
                self.bootstrap.initial_sha256 if self.bootstrap else ""
            )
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
                self.shards[site_id] = shard
            upload_initial = False
            if self.master is None and self.bootstrap is None and self.scope.may_bootstrap(site_id):
                self.bootstrap = Bootstrap(manifest, initial_sha256, site_id)
                upload_initial = True
            self._update_active(now)
            self.cond.notify_all()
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
                "completed_rounds": self.completed,
            }

    def _update_active(self, now: float) -> None:
        self.metrics.active_sites.set(len(self.sites.live(now)))

    def wait_round(
        self, site_id: str, token: str, after_round: int, max_wait_s: float
    ) -> tuple[str, Plan | None]:
        deadline = self.clock() + max(0.0, min(max_wait_s, 60.0))
        with self.cond:
            while True:
                now = self.clock()
                site = self.sites.auth(site_id, token, now)
                action, plan = self._next_action(site_id, after_round, now)
                if action == "DONE":
                    site.told_done = True
                    self.cond.notify_all()
                if action != "WAIT" or now >= deadline or self.stopping:
                    return action, plan
                # Wake within the lease: a site held in a long poll is alive, and the
                # auth() above renews its lease.
                self.cond.wait(timeout=min(deadline - now, self.sites.lease_s / 4))

    def _next_action(self, site_id: str, after_round: int, now: float) -> tuple[str, Plan | None]:
        if self.done:
            return "DONE", None
        if self.master is None:
            if (
                self.bootstrap is not None
                and not self.sites.is_live(self.bootstrap.site_id, now)
                and self.scope.may_bootstrap(site_id)
            ):
                # The bootstrap site went away; with a known scope any site may seed it
                # (its upload must match the expected digest), else only the named one.
                self.bootstrap.site_id = site_id
            if self.bootstrap is not None and self.bootstrap.site_id == site_id:
                return "UPLOAD_INITIAL", None
            return "WAIT", None
        r = self.round
        if (
            r is None
            or r.closing
            or site_id not in r.selected
            or site_id in r.uploads
            or after_round >= r.number
        ):
            return "WAIT", None
        sess = self.sessions.get((site_id, r.number, "delta"))
        return "TRAIN", Plan(
            r.number,
            self.exp.fl.local_steps,
            self.strategy.proximal_mu(),
            max(0.0, r.deadline - now),
            r.broadcast.sha256,
            sess.committed_chunks if sess else 0,
        )

    @property
    def expected_tensors(self) -> int | None:
        """How many tensors a registrant's manifest must list, when that is known: a
        manifest of another length is refused before it is parsed (read without the lock:
        set once)."""
        if self.manifest is not None:
            return len(self.manifest)
        return self.scope.num_tensors

    def authenticate(self, site_id: str, token: str) -> None:
        """Raise unless ``token`` is the live session of ``site_id`` (renews its lease)."""
        with self.cond:
            self.sites.auth(site_id, token, self.clock())

    def download(self, site_id: str, token: str, round: int) -> BroadcastImage:
        with self.cond:
            self.sites.auth(site_id, token, self.clock())
            r = self.round
            if r is None or r.number != round:
                cur = r.number if r else None
                raise FederationError(
                    "ABORTED",
                    "round_not_open",
                    f"round {round} is not open for download (open round: {cur})",
                )
            if site_id not in r.selected:
                # A site reads only what its round plan offers it.
                raise FederationError(
                    "PERMISSION_DENIED",
                    "not_selected",
                    f"site {site_id!r} is not sampled for round {round}; its plan offers "
                    "no download",
                )
            return r.broadcast

    def count_download(self, round: int, raw: int, wire: int) -> None:
        with self.cond:
            self.metrics.transfer_bytes.labels(direction="down", encoding="raw").inc(raw)
            self.metrics.transfer_bytes.labels(direction="down", encoding="wire").inc(wire)
            if self.round is not None and self.round.number == round:
                self.round.down_raw += raw
                self.round.down_wire += wire

    def touch(self, site_id: str) -> None:
        """Renew a site's lease while its transfer makes progress (no lock: one float)."""
        site = self.sites.sites.get(site_id)
        if site is not None:
            site.last_seen = self.clock()

    def site_lost(self, site_id: str, now: float) -> bool:
        """A round stops waiting for a site once its lease ran out (and the server has run
        a lease's length: after a restart, sites need that long to reconnect)."""
        return not self.sites.is_live(site_id, now) and now - self.started_at > self.sites.lease_s

    def accepting(self, round: int) -> bool:
        """Whether uploads for ``round`` can still count (read without the lock: a hint;
        commit_upload decides under it)."""
        r = self.round
        return r is not None and r.number == round and not r.closing

    def heartbeat(self, site_id: str, token: str, round: int) -> bool:
        with self.cond:
            now = self.clock()
            self.sites.auth(site_id, token, now)
            self._update_active(now)
            r = self.round
            return r is not None and r.number == round and not r.closing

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
    ) -> tuple[UploadSession | None, UploadRecord | None]:
        """The session to feed chunks to, or (None, record) for a replay of a committed one."""
        from dvla.server.upload_rules import check_upload_open

        with self.cond:
            self.sites.auth(site_id, token, self.clock())
            committed = check_upload_open(self, site_id, round, kind, fmt, wire_dtype, sha256)
            if committed is not None:
                return None, committed
            key = (site_id, round, kind)
            sess = self.sessions.get(key)
            if sess is not None and sess.sha256 != sha256 and start_seq == 0:
                sess.abort()  # a new update replaces an unfinished one
                sess = None
            if sess is None:
                if start_seq != 0:
                    raise FederationError(
                        "ABORTED",
                        "resume_mismatch",
                        f"no unfinished upload to resume at chunk {start_seq}; start at chunk 0",
                    )
                directory = self.state_dir / "uploads" / f"round-{round:06d}"
                sess = UploadSession(directory, site_id, round, kind, fmt, sha256, wire_dtype)
                self.sessions[key] = sess
            elif start_seq != sess.committed_chunks:
                raise FederationError(
                    "ABORTED",
                    "resume_mismatch",
                    f"upload resumes at chunk {start_seq} but the server "
                    f"holds {sess.committed_chunks}; resume there",
                )
            return sess, None

    def commit_upload(self, sess: UploadSession, record: UploadRecord) -> None:
        from dvla.server.uploads import write_record

        with self.cond:
            self.sessions.pop((sess.site_id, sess.round, sess.kind), None)
            sess.forget()
            if record.kind == "delta" and not self.accepting(record.round):
                record.path.unlink(missing_ok=True)
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "round_closed",
                    f"round {record.round} is closed; late uploads are dropped",
                )
            write_record(sess.directory, record)
            self.metrics.updates_committed.labels(kind=record.kind).inc()
            self.metrics.transfer_bytes.labels(direction="up", encoding="raw").inc(record.raw_bytes)
            self.metrics.transfer_bytes.labels(direction="up", encoding="wire").inc(
                record.wire_bytes
            )
            if record.kind == "initial":
                self._adopt_initial(record)
            elif self.round is not None and self.round.number == record.round:
                self.round.uploads[record.site_id] = record
            log.info(
                "upload.committed",
                site=record.site_id,
                round=record.round,
                kind=record.kind,
                num_samples=record.num_samples,
                wire_bytes=record.wire_bytes,
            )
            self.cond.notify_all()

    def _adopt_initial(self, record: UploadRecord) -> None:
        assert self.bootstrap is not None
        self.manifest = self.bootstrap.manifest
        self.initial_sha256 = record.sha256
        master = aligned_empty(record.raw_bytes // 4, np.float32)  # O_DIRECT checkpoints
        with open(record.path, "rb", buffering=0) as f:
            f.readinto(memoryview(master).cast("B"))
        self.master = master
        self.strategy_state = self._fresh_state({})
        self.bootstrap = None

    def drop_initial_uploads(self) -> None:
        """Once checkpoint 0 holds the initial global, its fp32 spool (13.4 GB for pi0.5 in
        full) and record are only disk: a restart resumes from the checkpoint."""
        uploads = self.state_dir / "uploads"
        for slot in (uploads / "slots").glob("*.initial.*.bin"):
            slot.unlink(missing_ok=True)
        shutil.rmtree(uploads / "round-000000", ignore_errors=True)

    def drop_session(self, sess: UploadSession) -> None:
        with self.cond:
            sess.abort()
            self.sessions.pop((sess.site_id, sess.round, sess.kind), None)

    # ------------------------------------------------------------------ coordinator
    def select_sites(self, number: int, live: list[str], carried: set[str]) -> set[str]:
        pool = sorted(set(live) | carried)
        frac = self.exp.fl.fraction_fit
        if frac >= 1.0:
            return set(pool)
        k = min(len(pool), max(self.exp.quorum, math.ceil(frac * len(pool))))
        rng = np.random.default_rng([self.exp.data.partitioning.seed, number])
        return set(rng.choice(pool, size=k, replace=False).tolist()) | carried

    def stop(self) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify_all()

    def all_told_done(self) -> bool:
        now = self.clock()
        return all(
            s.told_done
            for s in self.sites.sites.values()
            if now - s.last_seen <= self.sites.lease_s
        )

    def _selection_path(self, number: int) -> Path:
        return self.state_dir / "uploads" / f"round-{number:06d}" / "selected.json"

    def save_selection(self, number: int, selected: set[str]) -> None:
        """Persist a round's sites when it opens: a restarted server reopens the round
        with the same sites instead of those that happen to have reconnected."""
        write_json_atomic(self._selection_path(number), sorted(selected))

    def load_selection(self, number: int) -> set[str] | None:
        try:
            return set(json.loads(self._selection_path(number).read_text()))
        except (OSError, ValueError):
            return None

    def carried_uploads(self, number: int) -> dict[str, UploadRecord]:
        """Uploads committed for this round before a server restart."""
        return load_records(
            self.state_dir / "uploads" / f"round-{number:06d}",
            "delta",
            self.exp.transfer.chunk_size_bytes,
        )

    def resume_uploads(self, number: int, carried: dict[str, UploadRecord]) -> None:
        """Unfinished deltas of this round from before a server restart: their sites carry
        on from the next chunk the spool holds (the round plan says which)."""
        found = resume_sessions(
            self.state_dir / "uploads" / f"round-{number:06d}",
            "delta",
            self.stream_format("delta"),
            set(carried),
        )
        with self.cond:
            for site_id, sess in found.items():
                self.sessions.setdefault((site_id, number, "delta"), sess)

    def make_broadcast(self, number: int) -> BroadcastImage:
        assert self.master is not None
        return build_broadcast(
            self.master,
            number,
            self.state_dir / "broadcast",
            self.stream_format("broadcast"),
            level=self.exp.transfer.zstd_level,
        )
