"""The coordinator thread: open a round, wait until it can close, aggregate, checkpoint.

It drives the round state through ``Federation``'s coordinator methods and never takes
the federation's lock itself. It is the only writer of the master: it folds a round
into it after ``close_round`` (from then on the round accepts no upload) and takes it
from ``writable_model``, which refuses while a round accepts uploads, and only once the
round's broadcast encode is over (``_end_broadcast``). The next round opens as soon as
its broadcast's encode has started: its downloads follow the encoder
(``server/broadcast.py``).

A round's checkpoint is written while the next round runs (torchtitan's asynchronous
checkpointing, without the copy: the master is only read until the next fold, which
waits for the write). What it hides is I/O: writing a 100 M master (0.4 GB, O_DIRECT)
takes 0.6-0.7 s here with next to no CPU, and at 3.35 B it is a 13.4 GB file. A round counts as
completed (``rounds.jsonl``, the metrics, the sites' "done") once its checkpoint is on
disk, and its uploads' spool is kept until then: a server that dies before the write
ends restarts from the checkpoint before and folds the round again from that spool,
as it would after a crash in a synchronous write. A write that fails for good stops
the federation at once (exit code 6), whatever round is running.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from dvla.common.shard import ShardDeclaration
from dvla.server.aggregate import NonFiniteFold, SpooledUpdate
from dvla.server.broadcast import BroadcastImage
from dvla.server.checkpoint import Checkpoint, CheckpointError
from dvla.server.federation import Federation
from dvla.server.fold_guard import GuardedFold, guarded_fold
from dvla.server.privacy import charge_round, next_round_refusal
from dvla.server.rounds import ClosedRound
from dvla.server.secagg import UnmaskFailed, fold_masked
from dvla.server.secagg import summary as secagg_summary
from dvla.server.uploads import UploadRecord

log = structlog.get_logger("dvla.server")

CHECKPOINT_ATTEMPTS = 3


@dataclass
class Outcome:
    done: bool
    reason: str


def _weights(
    updates: list[UploadRecord], shards: dict[str, ShardDeclaration], weighting: str
) -> dict[str, float]:
    """FedAvg's n_k: each site's training shard, in frames or episodes (data.weighting).

    The shard a site declared when it registered (checked against the partition) wins
    over what an upload claims; an upload from a site not registered since a server
    restart is weighted by its own count.
    """
    episodes = weighting == "episodes"
    out = {}
    for u in updates:
        claimed = float((u.num_episodes if episodes else u.num_samples) or 1)
        shard = shards.get(u.site_id)
        if shard is None:
            out[u.site_id] = claimed
            continue
        out[u.site_id] = float((shard.num_episodes if episodes else shard.num_frames) or 1)
        if out[u.site_id] != claimed:
            log.warning(
                "round.weight_differs",
                site=u.site_id,
                claimed=claimed,
                registered=out[u.site_id],
                weighting=weighting,
            )
    return out


def _mean(updates: list[UploadRecord], metric: str) -> float | None:
    """The sample-weighted mean of a metric over the updates that report it."""
    vals = [(u.metrics[metric], u.num_samples) for u in updates if metric in u.metrics]
    return sum(v * n for v, n in vals) / sum(n for _, n in vals) if vals else None


class Coordinator:
    def __init__(self, fed: Federation) -> None:
        self.fed = fed
        # The next round's broadcast, its encode (CPU) started beside the checkpoint
        # write (I/O) as soon as the round before is folded.
        self._prebuilt: BroadcastImage | None = None
        # The open round's: the master is folded into only once its encode is over.
        self._broadcast: BroadcastImage | None = None
        # The checkpoint of the round last folded, written beside the next round.
        self._writing: Future[None] | None = None
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="dvla-checkpoint")
        # Counted at scrape time: the federation only recounts on a register or heartbeat,
        # so a site that died while the others wait would stay "active" until the next one.
        fed.metrics.active_sites.set_function(fed.live_sites)

    def run(self) -> Outcome:
        fed = self.fed
        if not fed.done:
            if not fed.wait_global():
                return Outcome(False, "stopped before the initial global model arrived")
            if fed.completed == 0 and fed.store.latest() is None:
                # Round 0, the initial global, is written before any round opens.
                self._write(self._checkpoint_of(0, None, fed.writable_model()))
                fed.drop_initial_uploads()
        try:
            while not fed.done:
                if fed.folded >= fed.total_rounds:
                    self._settle()  # the last round's checkpoint
                elif not self._run_round(fed.folded + 1):
                    self._settle()  # raises the write's error if that is what stopped us
                    self._end_broadcast()  # ... or the broadcast encode's
                    return Outcome(False, "stopped")
        finally:
            self._settle(quiet=True)  # never leave a checkpoint half written behind us
            for image in (self._broadcast, self._prebuilt):
                if image is not None:
                    image.cancel()
        log.info("experiment.done", rounds=fed.completed, stopped_early=fed.stopped_early)
        fed.wait_told_done(fed.exp.server.done_grace_s)
        return Outcome(True, fed.stopped_early or "experiment complete")

    def _run_round(self, number: int) -> bool:
        fed = self.fed
        recovered = fed.recover_round(number)  # deltas cut short by a restart carry on
        if self._over_budget(number, bool(recovered.carried), None):
            return True
        if not fed.wait_sites(carried=bool(recovered.carried)):
            return False
        if self._over_budget(number, bool(recovered.carried), fed.live_sites()):
            return True
        t_bc = time.perf_counter()
        broadcast, self._prebuilt = self._prebuilt, None
        if broadcast is None or broadcast.round != number:
            broadcast = fed.make_broadcast(number)
        # The round opens while its broadcast is encoded: downloads follow the encoder.
        self._broadcast = broadcast
        draw = fed.open_round(number, broadcast, time.perf_counter() - t_bc, recovered)
        log.info(
            "round.opened",
            round=number,
            sites=sorted(draw.sites),
            pool_size=draw.pool_size,
            quorum=draw.quorum,
            carried=sorted(recovered.carried),
            global_id=broadcast.identity.hex()[:16],
        )
        t_open = time.perf_counter()
        if not fed.wait_closable():
            return False
        self._close(fed.close_round(), t_open)
        return True

    def _over_budget(self, number: int, carried: bool, live: int | None) -> bool:
        """Privacy: round ``number`` would pass privacy.target_epsilon, so the run ends
        complete before it, its rounds kept (server/privacy.py; ``live`` None: before
        the sites are in, refused only if even the most amplified draw would pass it).
        A round with carried uploads passed this before a restart."""
        fed = self.fed
        if fed.privacy is None or carried:
            return False
        refusal = next_round_refusal(fed.privacy, number, live, fed.exp)
        if refusal is None:
            return False
        self._settle()  # done once the rounds folded are on disk
        fed.stop_early(refusal)
        return True

    def _end_broadcast(self) -> None:
        """The open round's broadcast encode is over (cancelled if the round closed
        before it ended): from here on the master may be written. An encode that failed
        stops the federation (its sites could not download the round)."""
        broadcast, self._broadcast = self._broadcast, None
        if broadcast is None:
            return
        if not broadcast.done:
            broadcast.cancel()
        err = broadcast.error
        if err is not None and not broadcast.cancelled:
            raise err

    def _close(self, r: ClosedRound, t_open: float) -> None:
        fed = self.fed
        self._settle()  # the master is folded into only once the round before is on disk
        self._end_broadcast()  # ... and once nothing reads it for this round's broadcast
        model = fed.writable_model()
        updates = r.updates
        weights = _weights(updates, r.shards, fed.exp.data.weighting)
        dp = fed.privacy  # central DP weights uniformly: a mean's sensitivity is C / n
        if dp is not None and dp.uniform:
            weights = dict.fromkeys(weights, 1.0)
        codec = fed.exp.transfer.codec("delta")
        spooled = [  # each norm as the upload summed it where it could (else None)
            SpooledUpdate(u.site_id, u.path, weights[u.site_id], codec, u.norm) for u in updates
        ]
        secagg_row = None
        if fed.secagg is not None:
            fold, secagg_row, weights = self._fold_masked(r, model)
        else:
            # Under central DP no update is left out by its norm against the others':
            # which ones would be depends on the data, past the clip that bounds them.
            fl = fed.exp.fl
            if dp is not None and dp.uniform:
                fl = fl.model_copy(update={"max_update_norm_ratio": None})
            fold = guarded_fold(
                model.master,
                spooled,
                fed.strategy,
                model.strategy_state,
                r.number,
                fl,
                lambda: self._restore(model),
                fed.metrics,
                clip_norm=dp.server_clip if dp is not None else None,
            )
        aggregation_s = fold.stats.seconds if fold.stats is not None else 0.0
        if fold.stats is not None:
            fed.metrics.aggregation_seconds.observe(aggregation_s)
        # The row describes what was folded; an update left out is named in "excluded".
        updates = [u for u in r.updates if u.site_id in fold.folded]
        train_loss = _mean(updates, "train_loss")
        row = {
            "round": r.number,
            "num_sites": len(updates),
            "train_loss": train_loss,
            "val_loss": _mean(updates, "val_loss"),
            "bytes_up_raw": sum(u.raw_bytes for u in r.updates),
            "bytes_up_wire": sum(u.wire_bytes for u in r.updates),
            "bytes_down_raw": r.down_raw,
            "bytes_down_wire": r.down_wire,
            "aggregation_s": round(aggregation_s, 6),
            "broadcast_s": round(r.broadcast_s, 6),
            "num_samples": sum(u.num_samples for u in updates),
            "weighting": "uniform" if dp is not None and dp.uniform else fed.exp.data.weighting,
            "plugins": fed.plugins,
            **r.draw.record(),  # drawn, pool_size, quorum
            "sites": {
                u.site_id: dict(
                    u.metrics,
                    num_samples=u.num_samples,
                    num_episodes=u.num_episodes,
                    weight=weights[u.site_id],
                )
                for u in updates
            },
        }
        if fold.excluded:
            row["excluded"] = {e.site_id: e.row() for e in fold.excluded}
        if secagg_row is not None:
            row["secure_aggregation"] = secagg_row
        if dp is not None and fold.stats is not None:
            row["privacy"] = charge_round(
                dp,
                r.number,
                len(r.draw.sites),
                r.draw.pool_size,
                fold.folded,
                fold.norms,
                {u.site_id: u.metrics for u in updates},
                fed.metrics,
            )
        row["duration_s"] = round(time.perf_counter() - t_open, 6)
        if train_loss is not None:
            fed.metrics.train_loss.set(train_loss)
        ckpt = self._checkpoint_of(r.number, row, model)
        fed.fold_round(r.number)
        log.info("round.folded", round=r.number, aggregation_s=round(aggregation_s, 3))
        # Both only read the master: the next round's broadcast (CPU) is encoded while the
        # checkpoint (I/O) is written, and the round opens at once, its downloads
        # following the encode.
        if r.number < fed.total_rounds:
            self._prebuilt = fed.make_broadcast(r.number + 1)
        self._writing = self._writer.submit(self._write_in_background, ckpt)

    def _masked_weights(self, r: ClosedRound) -> list[SpooledUpdate]:
        """The round's uploads with the weights their sites encoded (the roster's)."""
        fed = self.fed
        assert fed.secagg is not None
        roster = fed.secagg.load_roster(r.number, fed.layout.round_uploads(r.number))
        return [
            SpooledUpdate(u.site_id, u.path, roster.weight(u.site_id) if roster else 0.0)
            for u in r.updates
        ]

    def _fold_masked(
        self, r: ClosedRound, model: Any
    ) -> tuple[GuardedFold, dict[str, Any], dict[str, float]]:
        """Unmask the round's sum with its sites and fold its mean (server/secagg.py):
        no update is ever folded, or held, alone. Also the weights the sites encoded."""
        fed = self.fed
        cfg = fed.exp.privacy.secure_aggregation
        assert fed.secagg is not None and cfg is not None
        t0 = time.perf_counter()
        unmasking = failure = None
        stats = None
        spooled = self._masked_weights(r)
        try:
            if not spooled:
                raise UnmaskFailed("no_uploads", "the round has no upload to unmask")
            unmasking = fed.begin_unmask(r.number, [u.site_id for u in spooled])
            fed.wait_unmasked(unmasking, cfg.unmask_timeout_s)
            seeds, corrections = unmasking.result()
            inputs = {u.site_id: u for u in spooled}
            ordered = [inputs[s] for s in unmasking.inputs]
            unmask_s = time.perf_counter() - t0
            try:
                stats = fold_masked(
                    model.master,
                    [u.path for u in ordered],
                    [u.weight for u in ordered],
                    unmasking.roster.fp,
                    seeds,
                    corrections,
                    fed.strategy,
                    model.strategy_state,
                    r.number,
                )
            except NonFiniteFold as err:
                self._restore(model)
                raise UnmaskFailed("nonfinite_fold", str(err)) from None
        except UnmaskFailed as err:
            failure = err
            unmask_s = time.perf_counter() - t0
            log.error("secagg.unmask_failed", round=r.number, reason=err.reason, error=str(err))
            fed.metrics.updates_rejected.labels(reason=err.reason).inc()
        finally:
            fed.end_unmask(r.number)
        row = secagg_summary(unmasking, failure, unmask_s)
        if failure is None and unmasking is not None:
            log.info(
                "secagg.unmasked",
                round=r.number,
                inputs=len(unmasking.inputs),
                unresponsive=row["unresponsive"],
                unmask_s=round(unmask_s, 3),
            )
        folded = list(unmasking.inputs) if failure is None and unmasking is not None else []
        return GuardedFold(stats, folded, []), row, {u.site_id: u.weight for u in spooled}

    def _restore(self, model: Any) -> None:
        """Put the master, the strategy's buffers and scalars back as the last checkpoint
        holds them (a fold refused part-way): the coordinator folds only onto a
        checkpointed master. The checkpoint is read whole, a second master in memory
        for as long as the copy takes; this happens only for a refused fold."""
        fed = self.fed
        ckpt = fed.store.load(fed.completed)
        if ckpt is None or ckpt.master.shape != model.master.shape:
            raise CheckpointError(
                f"round {fed.completed}'s checkpoint is missing or of another scope: the "
                "master of a refused fold cannot be put back"
            )
        np.copyto(model.master, ckpt.master)
        for name, buf in model.strategy_state.items():
            saved = ckpt.strategy_state.get(name)
            if saved is not None and saved.shape == buf.shape:
                np.copyto(buf, saved)
            else:
                buf.fill(0)  # as a restarted server starts it (Federation._fresh_state)
        fed.strategy.load_scalar_state(ckpt.meta.get("strategy_scalars", {}))
        log.warning("round.master_restored", from_round=fed.completed)

    def _settle(self, quiet: bool = False) -> None:
        """Wait for the checkpoint being written, if any; raise what made it fail (logged
        only, with ``quiet``: an error already on its way out)."""
        writing, self._writing = self._writing, None
        if writing is None:
            return
        try:
            writing.result()
        except BaseException:
            if not quiet:
                raise

    def _write_in_background(self, ckpt: Checkpoint) -> None:
        try:
            self._write(ckpt)
        except BaseException:
            self.fed.stop()  # wake the coordinator, whatever it waits for: it raises this
            raise
        self.fed.drop_round_uploads(ckpt.round)

    def _checkpoint_of(
        self, number: int, round_metrics: dict[str, Any] | None, model: Any
    ) -> Checkpoint:
        fed = self.fed
        meta = {
            "experiment": fed.exp.name,
            "config_sha256": fed.exp.config_hash(),
            "initial_sha256": model.initial_sha256,
            # The digests follow the chunking (common/codec.py StreamDigest): a restart
            # under another chunk size is told so, not that the weights differ.
            "chunk_size_bytes": fed.exp.transfer.chunk_size_bytes,
            "completed_rounds": number,
            "strategy": fed.strategy.name,
            "strategy_scalars": fed.strategy.scalar_state(),
            "round_metrics": round_metrics,
            "written_unix": time.time(),
        }
        return Checkpoint(number, model.manifest, model.master, model.strategy_state, meta)

    def _write(self, ckpt: Checkpoint) -> None:
        """Write ``ckpt`` (three tries), then count its round as completed."""
        fed, number = self.fed, ckpt.round
        for attempt in range(1, CHECKPOINT_ATTEMPTS + 1):
            t_save = time.perf_counter()
            try:
                path = fed.store.save(ckpt)
                fed.metrics.checkpoint_seconds.observe(time.perf_counter() - t_save)
                break
            except CheckpointError as err:
                fed.metrics.checkpoint_failures.inc()
                log.error("checkpoint.failed", round=number, attempt=attempt, error=str(err))
                if attempt == CHECKPOINT_ATTEMPTS:
                    raise
        fed.complete_round(number, ckpt.meta["round_metrics"])
        log.info("checkpoint.written", round=number, path=str(path))
