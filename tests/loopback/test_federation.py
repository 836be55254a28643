"""A real dvla-server and two real dvla-client processes on 127.0.0.1."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dvla.client.backends.numpy_backend import (
    NumpyBackend,
    initial_scope,
    local_update,
    site_targets,
)
from dvla.common.config import load_config
from dvla.common.safetensors_flat import read_flat
from dvla.common.tensors import Manifest, TensorSpec
from tests.procs import scrape, start_client, start_server

pytestmark = pytest.mark.loopback

SITES = ("site-0", "site-1")


def _config(tmp: Path, rounds: int, step_time_s: float = 0.0, **fl: object) -> Path:
    cfg = {
        "name": "loopback",
        "backend": {
            "name": "numpy",
            "shapes": [[300, 40], [40], [7, 300]],
            "lr": 0.2,
            "step_time_s": step_time_s,
        },
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": rounds, "local_steps": 3, **fl},
        "transfer": {"chunk_size_bytes": 8192, "compression": "zstd_byte_shuffle"},
        "server": {"done_grace_s": 10, "keep_checkpoints": 10},
    }
    path = tmp / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _bf16(x: np.ndarray) -> np.ndarray:
    """bf16 rounding (nearest even) written out independently of dvla.common.tensors."""
    u = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    u = (u + 0x7FFF + ((u >> 16) & 1)) >> 16
    return (u.astype(np.uint32) << 16).view(np.float32)


def expected_master(config: Path, rounds: int) -> dict[str, np.ndarray]:
    """FedAvg of the sites' bf16 deltas over ``rounds`` rounds, recomputed here."""
    exp = load_config(config)
    cfg = exp.backend
    master = {k: v.astype(np.float64) for k, v in initial_scope(cfg).items()}
    weights = {s: NumpyBackend(cfg, site_id=s).num_train_samples() for s in SITES}
    total = sum(weights.values())
    for _ in range(rounds):
        glob = {k: _bf16(v.astype(np.float32)) for k, v in master.items()}
        for s in SITES:
            local = local_update(glob, site_targets(cfg, s), cfg.lr, exp.fl.local_steps)
            for k in master:
                master[k] += weights[s] / total * _bf16(local[k] - glob[k]).astype(np.float64)
    return {k: v.astype(np.float32) for k, v in master.items()}


def _manifest(config: Path) -> Manifest:
    cfg = load_config(config).backend
    return Manifest.of(
        TensorSpec(k, tuple(v.shape), "float32") for k, v in initial_scope(cfg).items()
    )


def _prom(path: Path) -> dict[str, float]:
    out = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            k, _, v = line.rpartition(" ")
            out[k] = float(v)
    return out


def _run_clean(tmp: Path, procs: list, rounds: int, **kw: object) -> Path:
    config = _config(tmp, rounds, **kw)
    server = start_server(config, tmp / "server", tmp)
    procs.append(server)
    for s in SITES:
        procs.append(start_client(server.ready["grpc_address"], s, tmp / s, tmp))
    for p in procs:
        assert p.wait(timeout=120) == 0, p.tail()
    return config


def test_two_sites_fedavg_matches_independent_computation(tmp_path: Path, procs: list) -> None:
    rounds = 3
    config = _run_clean(tmp_path, procs, rounds)
    ckpts = tmp_path / "server" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == [f"round-{r:06d}" for r in range(4)]
    meta = json.loads((ckpts / "round-000003" / "meta.json").read_text())
    assert meta["completed_rounds"] == 3 and meta["strategy"] == "fedavg"
    manifest = _manifest(config)
    flat = read_flat(ckpts / "round-000003" / "master.safetensors", manifest)
    want = expected_master(config, rounds)
    for spec, a, b in manifest.offsets():
        np.testing.assert_allclose(
            flat[a:b].reshape(spec.shape), want[spec.name], rtol=2e-6, atol=2e-6
        )
    # The round-0 checkpoint holds the sites' initial scope exactly.
    init = read_flat(ckpts / "round-000000" / "master.safetensors", manifest)
    cfg = load_config(config).backend
    for spec, a, b in manifest.offsets():
        assert np.array_equal(init[a:b].reshape(spec.shape), initial_scope(cfg)[spec.name])
    # ... and once it does, the initial upload's fp32 spool is gone (only disk by then).
    assert not list((tmp_path / "server" / "uploads").glob("slots/*.initial.*"))

    # Byte counters: what the server counted is what the sites sent and received.
    srv = _prom(tmp_path / "server" / "metrics.prom")
    sites = [_prom(tmp_path / s / "metrics.prom") for s in SITES]
    for d in ("up", "down"):
        for e in ("raw", "wire"):
            key_s = f'dvla_server_transfer_bytes_total{{direction="{d}",encoding="{e}"}}'
            key_c = f'dvla_client_transfer_bytes_total{{direction="{d}",encoding="{e}"}}'
            assert srv[key_s] == sum(c[key_c] for c in sites) > 0, (d, e)
    numel = manifest.numel
    # Up: one float32 initial scope + a bf16 delta per site per round.
    assert (
        srv['dvla_server_transfer_bytes_total{direction="up",encoding="raw"}']
        == numel * 4 + rounds * len(SITES) * numel * 2
    )
    assert srv["dvla_server_rounds_completed_total"] == rounds
    rows = [json.loads(x) for x in (tmp_path / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3]
    assert (
        sum(r["bytes_down_wire"] for r in rows)
        == srv['dvla_server_transfer_bytes_total{direction="down",encoding="wire"}']
    )
    assert all(r["num_sites"] == 2 and r["train_loss"] > 0 for r in rows)
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]


@pytest.mark.parametrize("strategy", ["fedavg", "fedadam"])
def test_server_killed_and_restarted_finishes_bit_identical(
    tmp_path: Path, procs: list, strategy: str
) -> None:
    rounds = 5
    clean = tmp_path / "clean"
    clean.mkdir()
    _run_clean(clean, procs, rounds, strategy={"name": strategy})
    procs.clear()
    want = clean / "server" / "checkpoints" / f"round-{rounds:06d}" / "master.safetensors"

    config = _config(tmp_path, rounds, step_time_s=0.1, strategy={"name": strategy})
    server = start_server(config, tmp_path / "server", tmp_path)
    procs.append(server)
    address = server.ready["grpc_address"]
    clients = [start_client(address, s, tmp_path / s, tmp_path) for s in SITES]
    procs.extend(clients)
    ckpt2 = tmp_path / "server" / "checkpoints" / "round-000002"
    deadline = time.monotonic() + 60
    while not ckpt2.exists():  # wait on a condition (the checkpoint), with a deadline
        assert time.monotonic() < deadline and server.alive(), server.tail()
        time.sleep(0.02)
    server.kill(signal.SIGKILL)
    t0 = time.monotonic()
    restarted = start_server(config, tmp_path / "server", tmp_path, name="server2", listen=address)
    procs.append(restarted)
    metrics_addr = restarted.ready["metrics_address"]
    assert scrape(metrics_addr)["dvla_server_round"] >= 2
    for p in (*clients, restarted):
        assert p.wait(timeout=120) == 0, p.tail()
    recover_s = time.monotonic() - t0
    got = tmp_path / "server" / "checkpoints" / f"round-{rounds:06d}" / "master.safetensors"
    assert got.read_bytes() == want.read_bytes()
    print(f"server restart: experiment finished {recover_s:.2f} s after the restart")
