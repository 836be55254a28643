"""Experiments with real dvla-server / dvla-client processes for the fault suite.

One model for every fault test (numpy backend, deterministic), so a faulty run's final
master is compared byte for byte with one clean run's checkpoint of the same round. The
transfer and lease settings a test changes do not enter the arithmetic; the in-process
replay below (the server's own aggregation over the backend's own deltas) checks that
once against the clean run, and gives the reference for runs whose membership differs by
design (a site that dies, joins late or is too late).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dvla.client.backend import TrainPlan
from dvla.client.backends.numpy_backend import NumpyBackend, initial_scope
from dvla.common.config import load_config
from dvla.common.safetensors_flat import read_flat
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits, flatten_f32, unflatten
from dvla.common.wire import UPLOAD_WINDOW_BYTES
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy
from tests.faults.proxy import Proxy
from tests.procs import Proc, scrape, start_client, start_server

SHAPES = [[1024, 512], [512], [256, 1024]]
CHUNK = 16384
NUMEL = sum(int(np.prod(s)) for s in SHAPES)
DELTA_BYTES = NUMEL * 2  # one bf16 delta or one broadcast, raw
INITIAL_BYTES = NUMEL * 4
# What a broken upload can have had in flight (sent, not yet processed by the server): the
# server's HTTP/2 flow-control window plus socket buffers. Seen here: up to 16 chunks of
# 16 KiB with gRPC's probed windows, up to 22 under load with the fixed 4 MiB one (which
# lets a stalled server hold all of this test's delta in flight). A bound for sanity, not
# a target.
IN_FLIGHT_MAX_BYTES = UPLOAD_WINDOW_BYTES + (1 << 20)


def config(
    tmp: Path,
    rounds: int,
    *,
    name: str = "exp.yaml",
    num_clients: int = 2,
    step_time_s: float = 0.0,
    local_steps: int = 3,
    fl: dict[str, Any] | None = None,
    server: dict[str, Any] | None = None,
    shapes: list[list[int]] | None = None,
    chunk: int = CHUNK,
) -> Path:
    cfg = {
        "name": "faults",
        "backend": {
            "name": "numpy",
            "shapes": shapes or SHAPES,
            "lr": 0.2,
            "step_time_s": step_time_s,
        },
        "data": {"partitioning": {"num_clients": num_clients}},
        "fl": {"rounds": rounds, "local_steps": local_steps, **(fl or {})},
        "transfer": {"chunk_size_bytes": chunk, "compression": "zstd_byte_shuffle"},
        "server": {"done_grace_s": 10, "keep_checkpoints": 50, **(server or {})},
    }
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / name
    path.write_text(yaml.safe_dump(cfg))
    return path


# ---------------------------------------------------------------------- waiting
def wait_for(
    cond: Callable[[], Any],
    timeout_s: float,
    what: str,
    procs: Iterable[Proc] = (),
    poll_s: float = 0.01,
) -> Any:
    """Poll ``cond`` until it is truthy; fail with the daemons' log tails at the deadline
    or when one of ``procs`` exits."""
    deadline = time.monotonic() + timeout_s
    procs = list(procs)
    while True:
        v = cond()
        if v:
            return v
        dead = [p for p in procs if not p.alive()]
        if dead or time.monotonic() > deadline:
            why = f"{dead[0].name} exited" if dead else f"not within {timeout_s:.0f} s"
            tails = "\n".join(p.tail(30) for p in procs)
            raise AssertionError(f"waiting for {what}: {why}\n{tails}")
        time.sleep(poll_s)  # polling files / endpoints: there is no event to wait on


def finish(procs: Iterable[Proc], timeout_s: float = 120) -> None:
    """Every process exits 0 (the experiment completed)."""
    for p in procs:
        rc = p.wait(timeout=timeout_s)
        assert rc == 0, p.tail(60)


# ---------------------------------------------------------------------- reading state
def events(proc_or_log: Proc | Path, event: str | None = None) -> list[dict[str, Any]]:
    """Log events of one process (a restarted one appends to the same file)."""
    if isinstance(proc_or_log, Proc):
        path, offset = proc_or_log.log, getattr(proc_or_log, "log_offset", 0)
    else:
        path, offset = proc_or_log, 0
    with open(path, "rb") as f:
        f.seek(offset)
        text = f.read().decode(errors="replace")
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if event is None or e.get("event") == event:
                out.append(e)
    return out


def prom(path: Path) -> dict[str, float]:
    out = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            k, _, v = line.rpartition(" ")
            out[k] = float(v)
    return out


def xfer(metrics: dict[str, float], side: str, direction: str, encoding: str = "raw") -> int:
    key = f'dvla_{side}_transfer_bytes_total{{direction="{direction}",encoding="{encoding}"}}'
    return int(metrics.get(key, 0))


def ckpt_dir(state: Path, round: int) -> Path:
    return state / "checkpoints" / f"round-{round:06d}"


def master_bytes(state: Path, round: int) -> bytes:
    return (ckpt_dir(state, round) / "master.safetensors").read_bytes()


def round_rows(state: Path) -> list[dict[str, Any]]:
    p = state / "rounds.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def rounds_lost(state: Path, rounds: int) -> int:
    """Rounds of the experiment that never completed (the last checkpoint's view), and
    rounds the round log lists other than once each."""
    done = [r for r in (state / "checkpoints").iterdir() if (r / "meta.json").exists()]
    completed = max(
        (json.loads((r / "meta.json").read_text())["completed_rounds"] for r in done), default=0
    )
    logged = [r["round"] for r in round_rows(state)]
    misses = sum(1 for n in range(1, rounds + 1) if logged.count(n) != 1)
    return max(rounds - completed, misses)


def membership(state: Path) -> list[list[str]]:
    return [sorted(r["sites"]) for r in sorted(round_rows(state), key=lambda r: r["round"])]


def proc_status(pid: int, field: str) -> int:
    """A number from /proc/PID/status, e.g. VmRSS (KiB) or Threads."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def rss_kib(pid: int) -> int:
    return proc_status(pid, "VmRSS")


def sigkill(p: Proc) -> None:
    os.kill(p.popen.pid, signal.SIGKILL)
    p.popen.wait(timeout=30)


# ---------------------------------------------------------------------- processes
class Lab:
    """The processes of one test: a server, sites, and the proxies between them."""

    def __init__(self, tmp: Path, procs: list[Proc], config: Path) -> None:
        self.tmp = tmp
        self.procs = procs
        self.config = config
        self.state = tmp / "server"
        self._server: Proc | None = None
        self.address = "127.0.0.1:0"
        self.proxies: list[Proxy] = []
        self._server_starts = 0

    def start_server(self, env: dict[str, str] | None = None) -> Proc:
        self._server_starts += 1
        name = "server" if self._server_starts == 1 else f"server{self._server_starts}"
        p = start_server(
            self.config,
            self.state,
            self.tmp,
            name=name,
            listen=self.address,
            env={"DVLA_FAULT_CHECKPOINT_WRITE": "", **(env or {})},
        )
        p.log_offset = 0  # type: ignore[attr-defined]
        self.procs.append(p)
        self._server = p
        self.address = p.ready["grpc_address"]  # a restart binds the same port
        return p

    @property
    def server(self) -> Proc:
        """The server process last started."""
        assert self._server is not None, "no server started"
        return self._server

    def start_site(
        self, site_id: str, via: str | None = None, extra: list[str] | None = None
    ) -> Proc:
        log = self.tmp / f"{site_id}.log"
        offset = log.stat().st_size if log.exists() else 0
        p = start_client(via or self.address, site_id, self.tmp / site_id, self.tmp, extra=extra)
        p.log_offset = offset  # type: ignore[attr-defined]
        p.name = f"{site_id}#{sum(1 for q in self.procs if q.name.startswith(site_id)) + 1}"
        self.procs.append(p)
        return p

    def proxy(self, name: str) -> Proxy:
        px = Proxy(self.address, name=name)
        self.proxies.append(px)
        return px

    def metrics(self) -> dict[str, float]:
        return scrape(self.server.ready["metrics_address"])

    def close(self) -> None:
        for px in self.proxies:
            px.close()


# ---------------------------------------------------------------------- reference
def reference_master(
    config_path: Path,
    members: list[list[str]],
    constant: dict[str, tuple[float, float]] | None = None,
) -> np.ndarray:
    """The master after ``len(members)`` rounds with these sites in each, computed in this
    process with the sites' own backend and the server's own aggregation. A site named in
    ``constant`` (a wire site) uploads (value, weight): that value in every element."""
    exp = load_config(config_path)
    assert exp.backend.name == "numpy"
    cfg = exp.backend.model_copy(update={"step_time_s": 0.0})  # no simulated compute here
    backends: dict[str, NumpyBackend] = {}
    manifest = NumpyBackend(cfg, site_id="x").manifest()
    master = flatten_f32(manifest, initial_scope(cfg)).copy()
    strategy = build_strategy(exp.fl.strategy)
    state: dict[str, np.ndarray] = {n: np.zeros_like(master) for n in strategy.state_names}
    with tempfile.TemporaryDirectory() as d:
        for number, sites in enumerate(members, start=1):
            glob = bf16_bits_to_f32(f32_to_bf16_bits(master))
            updates = []
            for s in sites:
                path = Path(d) / f"{s}.{number}.bin"
                if constant and s in constant:
                    value, weight = constant[s]
                    f32_to_bf16_bits(np.full(master.size, value, np.float32)).tofile(path)
                    updates.append(SpooledUpdate(s, path, weight))
                    continue
                b = backends.setdefault(s, NumpyBackend(cfg, site_id=s))
                b.set_scope(unflatten(manifest, glob))
                res = b.train(
                    TrainPlan(number, exp.fl.local_steps, strategy.configure_round(number))
                )
                bits = f32_to_bf16_bits(flatten_f32(manifest, res.delta))
                bits.tofile(path)
                updates.append(SpooledUpdate(s, path, float(res.num_samples)))
            aggregate(master, updates, strategy, state, number, exp.fl.clip_update_norm)
    return master


def read_master(state: Path, round: int, config_path: Path) -> np.ndarray:
    cfg = load_config(config_path).backend
    assert cfg.name == "numpy"
    manifest = NumpyBackend(cfg, site_id="x").manifest()
    return read_flat(ckpt_dir(state, round) / "master.safetensors", manifest)


def bit_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))
