"""A tiny SmolVLA federated under Flower's simulation and deployment runtimes and NVFlare's
simulator ends with the lerobot policy our own runtime ends with: the carriers move a real
policy's bf16 deltas and its scope's bootstrap site, not only the numpy backend's.

In `make test-runtimes` (marker runtimes_slow): a lerobot site builds torch and the
policy in every process. The numpy backend's runs under each runtime are in `make test`
(tests/runtimes/test_flower.py, test_nvflare.py).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tests.procs import run_tiny_federation

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot, pytest.mark.runtimes_slow]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """The tiny SmolVLA, its synthetic dataset and the run of our own runtime."""
    pytest.importorskip("lerobot")
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    tmp = tmp_path_factory.mktemp("tiny")
    data = make_synthetic_libero(
        tmp / "data", num_tasks=4, episodes_per_task=2, frames_per_episode=12
    )
    policy = build_tiny_policy("smolvla", tmp / "smolvla", data)
    local = run_tiny_federation(policy, data, tmp, "smolvla", out_name="local")
    return policy, data, local


@pytest.mark.parametrize(
    ("execution", "mode", "module"),
    [
        ("flower", "simulation", "flwr"),
        ("flower", "deployment", "flwr"),
        ("nvflare", "simulation", "nvflare"),
    ],
    ids=["flower-simulation", "flower-deployment", "nvflare-simulator"],
)
def test_tiny_smolvla_exports_the_local_policy(
    tmp_path: Path, tiny: tuple[Path, Path, Path], execution: str, mode: str, module: str
) -> None:
    pytest.importorskip(module)
    policy, data, local = tiny
    out = run_tiny_federation(
        policy,
        data,
        tmp_path,
        "smolvla",
        fl={"execution": execution, "runtime_mode": mode},
        out_name=f"{execution}-{mode}",
    )
    for name in ("model.safetensors", "config.json"):
        # Digests, not bytes: pytest's diff of two differing 1 MB files outruns the timeout.
        got, want = (_sha256(run / "final_policy" / name) for run in (out, local))
        assert got == want, name


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
