"""The coordinator thread: open a round, wait until it can close, aggregate, checkpoint.

It is the only writer of the master. Uploads for a round are refused once the round is
``closing``, so the master is never read by the aggregation while a handler could add to
the round; the broadcast of the next round is built before the round is announced.
"""

from __future__ import annotations

import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import structlog

from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.broadcast import BroadcastImage
from dvla.server.checkpoint import Checkpoint, CheckpointError
from dvla.server.federation import Federation, OpenRound

log = structlog.get_logger("dvla.server")

CHECKPOINT_ATTEMPTS = 3


@dataclass
class Outcome:
    done: bool
    reason: str


def _wait_until(fed: Federation, ready, timeout_s: float | None = None) -> bool:  # type: ignore[no-untyped-def]
    """Wait on the federation's condition until ready() or stop; True when ready."""
    end = None if timeout_s is None else fed.clock() + timeout_s
    with fed.cond:
        while not fed.stopping:
            if ready():
                return True
            wait = 1.0 if end is None else min(1.0, end - fed.clock())
            if wait <= 0:
                return False
            # 1 s cap: leases and deadlines advance with the clock, not with notifications.
            fed.cond.wait(timeout=wait)
    return False


def _weights(fed: Federation, updates: list) -> dict[str, float]:  # type: ignore[type-arg]
    """FedAvg's n_k: each site's training shard, in frames or episodes (data.weighting).

    The shard a site declared when it registered (checked against the partition) wins
    over what an upload claims; an upload from a site not registered since a server
    restart is weighted by its own count.
    """
    episodes = fed.exp.data.weighting == "episodes"
    with fed.cond:
        shards = dict(fed.shards)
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
                weighting=fed.exp.data.weighting,
            )
    return out


class Coordinator:
    def __init__(self, fed: Federation) -> None:
        self.fed = fed
        # The next round's broadcast, encoded (CPU) while the checkpoint is written (I/O).
        self._prebuilt: tuple[int, Future[BroadcastImage]] | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="dvla-broadcast")
        # Counted at scrape time: the federation only recounts on a register or heartbeat,
        # so a site that died while the others wait would stay "active" until the next one.
        fed.metrics.active_sites.set_function(self._live_sites)

    def _live_sites(self) -> int:
        with self.fed.cond:
            return len(self.fed.sites.live(self.fed.clock()))

    def run(self) -> Outcome:
        fed = self.fed
        if not fed.done:
            if not _wait_until(fed, lambda: fed.master is not None):
                return Outcome(False, "stopped before the initial global model arrived")
            if fed.completed == 0 and fed.store.latest() is None:
                self._checkpoint(round_metrics=None)  # round 0: the initial global
                fed.drop_initial_uploads()
        while not fed.done:
            if not self._run_round(fed.completed + 1):
                return Outcome(False, "stopped")
        log.info("experiment.done", rounds=fed.completed)
        _wait_until(fed, fed.all_told_done, fed.exp.server.done_grace_s)
        return Outcome(True, "experiment complete")

    def _quorum_live(self) -> bool:
        fed = self.fed
        return len(fed.sites.live(fed.clock())) >= fed.exp.quorum

    def _run_round(self, number: int) -> bool:
        fed = self.fed
        carried = fed.carried_uploads(number)
        fed.resume_uploads(number, carried)  # deltas cut short by a restart carry on
        chosen = fed.load_selection(number)  # the round was open before a restart
        if not _wait_until(fed, lambda: carried or self._quorum_live()):
            return False
        t_bc = time.perf_counter()
        if self._prebuilt is not None and self._prebuilt[0] == number:
            broadcast = self._prebuilt[1].result()
        else:
            broadcast = fed.make_broadcast(number)
        self._prebuilt = None
        broadcast_s = time.perf_counter() - t_bc
        with fed.cond:
            now = fed.clock()
            selected = set(carried) | (
                chosen
                if chosen is not None
                else fed.select_sites(number, fed.sites.live(now), set(carried))
            )
            fed.save_selection(number, selected)
            r = OpenRound(
                number,
                selected,
                now,
                now + fed.exp.fl.round_timeout_s,
                broadcast,
                uploads={k: v for k, v in carried.items() if k in selected},
                broadcast_s=broadcast_s,
            )
            fed.round = r
            fed.metrics.round.set(number)
            fed.metrics.selected_sites.set(len(selected))
            fed.cond.notify_all()
        log.info(
            "round.opened",
            round=number,
            sites=sorted(selected),
            carried=sorted(carried),
            global_wire_bytes=broadcast.wire_bytes,
        )
        t_open = time.perf_counter()
        if not _wait_until(fed, lambda: self._can_close(r)):
            return False
        with fed.cond:
            r.closing = True
            updates = sorted(r.uploads.values(), key=lambda u: u.site_id)
        # No round waits on a site now: the "selected site gone" alert compares this with
        # the active sites, and sites may leave once the experiment is done.
        fed.metrics.selected_sites.set(0)
        self._close(r, updates, t_open)
        return True

    def _can_close(self, r: OpenRound) -> bool:
        fed = self.fed
        now = fed.clock()
        got = len(r.uploads)
        if r.selected <= set(r.uploads):
            return True
        if got < fed.exp.quorum:
            if now >= r.deadline:
                r.deadline = now + fed.exp.fl.round_timeout_s
                log.warning(
                    "round.quorum_missed", round=r.number, uploads=got, quorum=fed.exp.quorum
                )
            return False
        pending = r.selected - set(r.uploads)
        if all(fed.site_lost(s, now) for s in pending):
            log.warning("round.sites_lost", round=r.number, sites=sorted(pending))
            return True
        return now >= r.deadline

    def _close(self, r: OpenRound, updates: list, t_open: float) -> None:  # type: ignore[type-arg]
        fed = self.fed
        assert fed.master is not None
        weights = _weights(fed, updates)
        spooled = [SpooledUpdate(u.site_id, u.path, weights[u.site_id]) for u in updates]
        stats = aggregate(
            fed.master,
            spooled,
            fed.strategy,
            fed.strategy_state,
            r.number,
            fed.exp.fl.clip_update_norm,
        )
        fed.metrics.aggregation_seconds.observe(stats.seconds)
        total = sum(u.num_samples for u in updates)
        losses = [
            (u.metrics["train_loss"], u.num_samples) for u in updates if "train_loss" in u.metrics
        ]
        train_loss = sum(v * n for v, n in losses) / sum(n for _, n in losses) if losses else None
        vals = [(u.metrics["val_loss"], u.num_samples) for u in updates if "val_loss" in u.metrics]
        row = {
            "round": r.number,
            "num_sites": len(updates),
            "train_loss": train_loss,
            "val_loss": (sum(v * n for v, n in vals) / sum(n for _, n in vals)) if vals else None,
            "bytes_up_raw": sum(u.raw_bytes for u in updates),
            "bytes_up_wire": sum(u.wire_bytes for u in updates),
            "bytes_down_raw": r.down_raw,
            "bytes_down_wire": r.down_wire,
            "aggregation_s": round(stats.seconds, 6),
            "broadcast_s": round(r.broadcast_s, 6),
            "num_samples": total,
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
        if r.number < fed.total_rounds:
            t_bc = time.perf_counter()
            fut = self._pool.submit(fed.make_broadcast, r.number + 1)
            self._prebuilt = (r.number + 1, fut)
        self._checkpoint(row, t_open)
        if self._prebuilt is not None:
            self._prebuilt[1].result()  # the time the next round waits for it, if any
            seconds = time.perf_counter() - t_bc
            log.debug("broadcast.prebuilt", round=r.number + 1, seconds=round(seconds, 3))
        if train_loss is not None:
            fed.metrics.train_loss.set(train_loss)
        shutil.rmtree(fed.state_dir / "uploads" / f"round-{r.number:06d}", ignore_errors=True)

    def _checkpoint(self, round_metrics: dict | None, t_open: float | None = None) -> None:  # type: ignore[type-arg]
        fed = self.fed
        assert fed.master is not None and fed.manifest is not None
        number = fed.completed + (1 if round_metrics is not None else 0)
        if round_metrics is not None and t_open is not None:
            round_metrics["duration_s"] = round(time.perf_counter() - t_open, 6)
        meta = {
            "experiment": fed.exp.name,
            "config_sha256": fed.exp.config_hash(),
            "initial_sha256": fed.initial_sha256,
            "completed_rounds": number,
            "strategy": fed.strategy.name,
            "strategy_scalars": fed.strategy.scalar_state(),
            "round_metrics": round_metrics,
            "written_unix": time.time(),
        }
        ckpt = Checkpoint(number, fed.manifest, fed.master, fed.strategy_state, meta)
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
        with fed.cond:
            fed.completed = number
            fed.round = None
            if round_metrics is not None:
                fed.roundlog.append(round_metrics)
                fed.metrics.rounds_completed.inc()
                fed.metrics.round_duration.observe(round_metrics.get("duration_s", 0.0))
            fed.cond.notify_all()
        log.info("checkpoint.written", round=number, path=str(path))
