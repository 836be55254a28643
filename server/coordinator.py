"""The coordinator thread: open a round, wait until it can close, aggregate, checkpoint.

It drives the round state through ``Federation``'s coordinator methods and never takes
the federation's lock itself. It is the only writer of the master: it takes it from
``writable_model`` after ``close_round`` (from then on the round accepts no upload) and
folds the round into it. The next round's broadcast is encoded behind the fold, chunk by
chunk as the master's blocks become final, and the next round opens on it at once: its
sites download the chunks already final while the server folds the rest. Its uploads
(which need the whole broadcast first) are only spooled; the master is read again only
by the broadcast encode, behind the fold, and by the checkpoint, after it.

A round's checkpoint is written while the next round runs (torchtitan's asynchronous
checkpointing, without the copy: the master is only read until the next fold, which
waits for the write). At 100 M parameters here the write is 0.7 s of a 2.6 s round,
almost all of it the disk's; at 3.35 B it is a 13.4 GB file. A round counts as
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

import structlog

from dvla.common.pipeline import Watermark
from dvla.common.shard import ShardDeclaration
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.broadcast import BroadcastImage
from dvla.server.checkpoint import Checkpoint, CheckpointError
from dvla.server.federation import Federation
from dvla.server.rounds import ClosedRound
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
        # The next round's broadcast: its image (served while it fills) and its encode.
        self._prebuilt: tuple[int, BroadcastImage, Future[BroadcastImage]] | None = None
        self._t_open = time.perf_counter()  # when the open round opened
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="dvla-broadcast")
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
                    self._raise_encode_error()
                    return Outcome(False, "stopped")
        finally:
            self._settle(quiet=True)  # never leave a checkpoint half written behind us
        log.info("experiment.done", rounds=fed.completed)
        fed.wait_told_done(fed.exp.server.done_grace_s)
        return Outcome(True, "experiment complete")

    def _run_round(self, number: int) -> bool:
        fed = self.fed
        if not (fed.is_open(number) or self._open(number, wait=True)):
            return False
        if not fed.wait_closable():
            return False
        self._close(fed.close_round(), self._t_open)
        return True

    def _open(self, number: int, wait: bool) -> bool:
        """Open round ``number`` on its broadcast: the one being encoded behind the fold
        of the round before, if any. Without ``wait``, only if a quorum of sites is live
        now (the fold then goes on with the round open); False: not opened (stopped, or
        no quorum yet)."""
        fed = self.fed
        recovered = fed.recover_round(number)  # deltas cut short by a restart carry on
        carried = bool(recovered.carried)
        if not (fed.wait_sites(carried) if wait else fed.sites_ready(carried)):
            return False
        t_bc = time.perf_counter()
        if self._prebuilt is not None and self._prebuilt[0] == number:
            broadcast = self._prebuilt[1]  # complete, or still filled behind the fold
        else:
            broadcast = fed.make_broadcast(number)
        selected = fed.open_round(number, broadcast, time.perf_counter() - t_bc, recovered)
        log.info(
            "round.opened",
            round=number,
            sites=sorted(selected),
            carried=sorted(recovered.carried),
            global_wire_bytes=broadcast.wire_bytes if broadcast.complete else None,
            streamed=not broadcast.complete,
        )
        self._t_open = time.perf_counter()
        return True

    def _raise_encode_error(self) -> None:
        """A broadcast that failed to build stopped the federation: raise its error."""
        if self._prebuilt is not None and self._prebuilt[2].done():
            self._prebuilt[2].result()

    def _encode_done(self, fut: Future[BroadcastImage]) -> None:
        if fut.exception() is not None:
            log.error("broadcast.failed", error=str(fut.exception()))
            self.fed.stop()  # no site can download the round: stop, and raise it (run)
        else:
            image = fut.result()
            log.info("broadcast.built", round=image.round, wire_bytes=image.wire_bytes)

    def _close(self, r: ClosedRound, t_open: float) -> None:
        fed = self.fed
        self._settle()  # the master is folded into only once the round before is on disk
        model = fed.writable_model()
        updates = r.updates
        weights = _weights(updates, r.shards, fed.exp.data.weighting)
        spooled = [SpooledUpdate(u.site_id, u.path, weights[u.site_id]) for u in updates]
        # The next round opens now, on a broadcast encoded behind the fold chunk by chunk
        # as the master's blocks become final: the sites download while the server folds.
        final = Watermark()
        fed.fold_round(r.number)  # over: the master is folded from here, the next may open
        if r.number < fed.total_rounds:
            image = fed.pending_broadcast(r.number + 1)
            fut = self._pool.submit(fed.make_broadcast, r.number + 1, final, image)
            fut.add_done_callback(self._encode_done)
            self._prebuilt = (r.number + 1, image, fut)
            self._open(r.number + 1, wait=False)
        try:
            stats = aggregate(
                model.master,
                spooled,
                fed.strategy,
                model.strategy_state,
                r.number,
                fed.exp.fl.clip_update_norm,
                progress=final.advance,
            )
        except BaseException:
            final.fail()  # the encode stops (its downloads end); this error is raised
            raise
        log.info("round.folded", round=r.number, aggregation_s=round(stats.seconds, 3))
        fed.metrics.aggregation_seconds.observe(stats.seconds)
        train_loss = _mean(updates, "train_loss")
        row = {
            "round": r.number,
            "num_sites": len(updates),
            "train_loss": train_loss,
            "val_loss": _mean(updates, "val_loss"),
            "bytes_up_raw": sum(u.raw_bytes for u in updates),
            "bytes_up_wire": sum(u.wire_bytes for u in updates),
            "bytes_down_raw": r.down_raw,
            "bytes_down_wire": r.down_wire,
            "aggregation_s": round(stats.seconds, 6),
            "broadcast_s": round(r.broadcast_s, 6),
            "num_samples": sum(u.num_samples for u in updates),
            "weighting": fed.exp.data.weighting,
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
        row["duration_s"] = round(time.perf_counter() - t_open, 6)
        if train_loss is not None:
            fed.metrics.train_loss.set(train_loss)
        ckpt = self._checkpoint_of(r.number, row, model)
        self._writing = self._writer.submit(self._write_in_background, ckpt)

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
