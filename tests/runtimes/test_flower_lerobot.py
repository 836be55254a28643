"""A tiny SmolVLA federated under Flower ends with the same lerobot policy as under our
own runtime: the same sites train on the same shards, and the fold is ours."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tests.procs import run_tiny_federation

pytest.importorskip("flwr", reason="Flower is the .[flower] extra (make install has it)")
pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]


def test_tiny_smolvla_under_flower_exports_the_local_policy(tmp_path: Path) -> None:
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    data = make_synthetic_libero(
        tmp_path / "data", num_tasks=4, episodes_per_task=2, frames_per_episode=12
    )
    policy = build_tiny_policy("smolvla", tmp_path / "smolvla", data)
    local = run_tiny_federation(policy, data, tmp_path, "smolvla", out_name="local")
    flower = run_tiny_federation(
        policy,
        data,
        tmp_path,
        "smolvla",
        fl={"execution": "flower", "runtime_mode": "simulation"},
        out_name="flower",
    )
    for name in ("model.safetensors", "config.json"):
        # Digests, not bytes: pytest's diff of two differing 1 MB files outruns the timeout.
        got, want = (_sha256(run / "final_policy" / name) for run in (flower, local))
        assert got == want, name


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
