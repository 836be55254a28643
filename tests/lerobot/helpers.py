"""Shared builders for the lerobot backend tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dvla.client.backends import SiteData, build_backend
from dvla.common.config import ExperimentConfig, parse_config

# Episodes 0-5 are tasks 0 and 1 of the synthetic data (3 episodes per task).
SHARD = [0, 1, 2, 3, 4, 5]


def make_exp(
    pretrained: Path,
    dataset: Path,
    policy: str,
    scope: str = "full",
    *,
    lr: float = 1e-3,
    rounds: int = 4,
    local_steps: int = 5,
    lora: dict[str, Any] | None = None,
    batch_size: int = 4,
    outside_scope: str | None = None,
) -> ExperimentConfig:
    backend: dict[str, Any] = {
        "name": "lerobot",
        "policy": policy,
        "pretrained": str(pretrained),
        "scope": scope,
        "batch_size": batch_size,
        "device": "cpu",
        "lr": lr,
    }
    if lora is not None:
        backend["lora"] = lora
    if scope in ("action_head", "backbone"):
        backend["outside_scope"] = outside_scope or "personal"
    return parse_config(
        {
            "name": f"test-{policy}-{scope}",
            "backend": backend,
            "data": {"repo_id": str(dataset)},
            "fl": {"rounds": rounds, "local_steps": local_steps},
        }
    )


def make_backend(
    exp: ExperimentConfig,
    state_dir: Path,
    site_id: str = "site-0",
    episodes: list[int] | None = None,
):
    return build_backend(
        exp,
        site_id=site_id,
        data=SiteData(source=None, episodes=episodes or SHARD),
        state_dir=state_dir,
    )


def params_by_name(backend, names) -> dict[str, np.ndarray]:
    named = dict(backend.policy.named_parameters())
    return {n: named[n].detach().float().cpu().numpy().copy() for n in names}


def perturbed(
    values: dict[str, np.ndarray], seed: int = 0, scale: float = 0.01
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        k: (v + scale * rng.standard_normal(v.shape)).astype(np.float32) for k, v in values.items()
    }
