"""A site that trains as several data-parallel processes (``dvla-client --processes N``).

The processes are started the way ``accelerate launch`` / torchrun start them: each gets
RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR and MASTER_PORT, and the
lerobot backend's Accelerator (``backends/lerobot_step.py``) finds the process group
already formed and wraps the policy in DDP: gloo on CPU, NCCL (with gloo beside it) on
CUDA, one GPU per process. Only rank 0, the ``dvla-client`` process itself, speaks to the
server. Each round it posts the plan on the group's store, broadcasts the global it
downloaded to the other ranks, and all ranks run the round's steps together; DDP keeps
their parameters equal, so rank 0's delta is the site's and nothing needs gathering.

Ranks >= 1 (``python -m dvla.client.ranks SPEC``) build the same backend from the same
experiment and shard and load the same personal state. They ignore SIGINT and SIGTERM
(a Ctrl-C or systemd's stop reaches every process of the site, and a rank that left
mid-step would break the step for all): rank 0 stops them by posting ``stop``, and the
kernel kills them if rank 0 dies (PR_SET_PDEATHSIG). A rank that exits on its own is
noticed by a watchdog thread in rank 0, which stops the site: ``dvla-client`` exits 1
(systemd restarts it) and resumes the round from its state directory.

Rendezvous uses a TCPStore that rank 0 binds on 127.0.0.1 port 0: ranks of one site
share a machine.
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("dvla.client")

STOP = "stop"
TRAIN = "train"
# The pooled normalizer a round's plan carried to rank 0: every rank swaps it in.
NORMALIZER = "normalizer"
# A rank that has not joined the group this long after it was started is a failed start.
JOIN_TIMEOUT = timedelta(minutes=10)
# Rounds may wait hours for other sites between commands; the store waits as long.
COMMAND_TIMEOUT = timedelta(days=30)
# How long rank 0 waits for a failing collective to raise once a rank is known lost.
LOST_GRACE_S = 30.0


class RankLost(RuntimeError):
    """A training process of this site exited while the site was running."""


@dataclasses.dataclass(frozen=True)
class RankSpec:
    """What a rank needs to build the same backend as rank 0 (written as JSON)."""

    experiment_json: str
    site_id: str
    state_dir: str
    data: dict[str, Any]
    world_size: int
    master_port: int

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def load(cls, path: Path) -> RankSpec:
        return cls(**json.loads(path.read_text()))


def rank_env(rank: int, world_size: int, port: int, threads: int) -> dict[str, str]:
    """accelerate launch's variables for ``rank`` (one node)."""
    return {
        "RANK": str(rank),
        "LOCAL_RANK": str(rank),
        "WORLD_SIZE": str(world_size),
        "LOCAL_WORLD_SIZE": str(world_size),
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
        # accelerate picks a CPU thread count itself (through psutil) when this is unset.
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", str(threads)),
    }


def _backend_name(device: str) -> str:
    return "cuda:nccl,cpu:gloo" if device == "cuda" else "gloo"


def join_group(store: Any, rank: int, world_size: int, device: str) -> None:
    import torch.distributed as dist

    dist.init_process_group(
        _backend_name(device),
        store=dist.PrefixStore("pg", store),
        rank=rank,
        world_size=world_size,
        timeout=JOIN_TIMEOUT,
    )


def broadcast_scope(scope: list[Any]) -> None:
    """Rank 0's scope tensors to every rank, in place (a collective: all ranks call it)."""
    import torch
    import torch.distributed as dist

    with torch.no_grad():
        for param in scope:
            dist.broadcast(param.data, src=0)


_current: RankGroup | None = None


def current() -> RankGroup | None:
    """The group this process is rank 0 of (None: a one-process site, or a rank >= 1)."""
    return _current


class RankGroup:
    """Rank 0's side: starts ranks 1..N-1, posts their commands, watches them."""

    def __init__(
        self,
        processes: int,
        experiment_json: str,
        site_id: str,
        state_dir: Path,
        data: Any,
        device: str,
        threads: int,
    ) -> None:
        import torch.distributed as dist

        self.processes = processes
        self.lost: str | None = None
        self._lost_event = threading.Event()
        self._closing = False
        self._on_lost: Callable[[], None] | None = None
        self._seq = 0
        self.store = dist.TCPStore(
            "127.0.0.1", 0, processes, is_master=True, timeout=JOIN_TIMEOUT,
            wait_for_workers=False,
        )  # fmt: skip
        port = int(self.store.port)
        rank_dir = Path(state_dir) / "ranks"
        rank_dir.mkdir(parents=True, exist_ok=True)
        spec = RankSpec(
            experiment_json,
            site_id,
            str(state_dir),
            dataclasses.asdict(data),
            processes,
            port,
        )
        spec_path = rank_dir / "spec.json"
        spec.save(spec_path)
        self.children: dict[int, subprocess.Popen[bytes]] = {}
        for rank in range(1, processes):
            env = os.environ | rank_env(rank, processes, port, threads)
            self.children[rank] = subprocess.Popen(
                [sys.executable, "-m", "dvla.client.ranks", str(spec_path)],
                env=env,
                stdin=subprocess.DEVNULL,
            )
            (rank_dir / f"rank-{rank}.pid").write_text(f"{self.children[rank].pid}\n")
        log.info(
            "site.ranks_started",
            processes=processes,
            pids=[p.pid for p in self.children.values()],
            port=port,
        )
        os.environ.update(rank_env(0, processes, port, threads))
        self._watchdog = threading.Thread(target=self._watch, name="rank-watchdog", daemon=True)
        self._watchdog.start()
        join_group(self.store, 0, processes, device)
        global _current
        _current = self

    # ------------------------------------------------------------------ watchdog
    def on_lost(self, callback: Callable[[], None]) -> None:
        """What to do when a rank is lost (the daemon's stop); run at once if it was."""
        self._on_lost = callback
        if self.lost is not None:
            callback()

    def _watch(self) -> None:
        while not self._closing:
            for rank, proc in self.children.items():
                try:
                    code = proc.wait(timeout=0.5)
                except subprocess.TimeoutExpired:
                    continue
                if self._closing:
                    return
                how = f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"
                self.lost = f"training process rank {rank} of {self.processes} exited ({how})"
                log.error("site.rank_lost", rank=rank, returncode=code)
                self._lost_event.set()
                if self._on_lost is not None:
                    self._on_lost()
                # A collective waiting on the lost rank may never raise: if the site has
                # not stopped by then, it exits as it would have.
                timer = threading.Timer(LOST_GRACE_S, self._last_resort)
                timer.daemon = True
                timer.start()
                return

    def _last_resort(self) -> None:
        if not self._closing:
            print(f"dvla-client: {self.lost}; stopping the site", file=sys.stderr, flush=True)
            os._exit(1)

    def wait_lost(self, timeout: float) -> bool:
        """Whether a rank is lost, waiting up to ``timeout`` s for the watchdog to see it
        (a collective fails on rank 0 as soon as a peer's socket closes)."""
        return self._lost_event.wait(timeout)

    # ------------------------------------------------------------------ commands
    def post(self, command: str, payload: Any = None) -> None:
        if self.lost is not None:
            raise RankLost(self.lost)
        self.store.set(f"cmd/{self._seq}", pickle.dumps((command, payload)))  # type: ignore[arg-type]
        self._seq += 1

    def close(self, timeout: float = 60.0) -> None:
        """Stop every rank (they finish no step: rank 0 calls this between rounds)."""
        if self._closing:
            return
        self._closing = True
        if self.lost is None:
            try:
                self.store.set(f"cmd/{self._seq}", pickle.dumps((STOP, None)))  # type: ignore[arg-type]
            except Exception as err:  # the store is rank 0's own server: unlikely
                log.warning("site.ranks_stop_failed", error=str(err))
        for rank, proc in self.children.items():
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                log.warning("site.rank_killed", rank=rank)
                proc.kill()
                proc.wait()
        import torch.distributed as dist

        if dist.is_initialized() and self.lost is None:
            dist.destroy_process_group()
        global _current
        _current = None
        log.info("site.ranks_stopped", processes=self.processes)


# ---------------------------------------------------------------------- ranks >= 1
def _die_with_parent() -> None:
    """SIGKILL this rank when rank 0 exits, however it exits (Linux's PR_SET_PDEATHSIG)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)


def worker_main(spec_path: Path) -> int:
    parent = os.getppid()
    _die_with_parent()
    if os.getppid() != parent:  # rank 0 died before the signal was armed
        return 1
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import torch.distributed as dist

    from dvla.client.backends import SiteData
    from dvla.client.backends.lerobot_backend import LerobotBackend, resolve_device
    from dvla.common.config import parse_config
    from dvla.common.logs import configure_logging

    spec = RankSpec.load(spec_path)
    rank = int(os.environ["RANK"])
    configure_logging("info")
    structlog.contextvars.bind_contextvars(site=spec.site_id, rank=rank)
    exp = parse_config(json.loads(spec.experiment_json), f"rank spec {spec_path}")
    store = dist.TCPStore(
        "127.0.0.1", spec.master_port, spec.world_size, is_master=False, timeout=JOIN_TIMEOUT
    )
    device = resolve_device(getattr(exp.backend, "device", "cpu"))
    join_group(store, rank, spec.world_size, device)
    state_dir = Path(spec.state_dir)
    backend = LerobotBackend(
        exp, site_id=spec.site_id, data=SiteData(**spec.data), state_dir=state_dir
    )
    backend.load_personal(state_dir / "personal")
    log.info("rank.ready", processes=spec.world_size)
    store.set_timeout(COMMAND_TIMEOUT)
    seq = 0
    while True:
        command, payload = pickle.loads(store.get(f"cmd/{seq}"))
        seq += 1
        if command == STOP:
            log.info("rank.stopped")
            dist.destroy_process_group()
            return 0
        if command == NORMALIZER:
            backend.set_normalizer(*payload)
            continue
        if command != TRAIN:
            raise RuntimeError(f"rank {rank}: unknown command {command!r} from rank 0")
        broadcast_scope(backend.scope_tensors)
        backend.scope_received()
        log.info("rank.train_start", round=payload.round)
        backend.train(payload)


if __name__ == "__main__":
    sys.exit(worker_main(Path(sys.argv[1])))
