"""Partial scopes of a real lerobot policy federated by real daemons: `decent-vla run` on a
tiny SmolVLA (the full scope of each policy: tests/loopback/test_paper_standins.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dvla.common.safetensors_flat import read_arrays
from tests.procs import run_tiny_federation

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    root = tmp_path_factory.mktemp("assets")
    data = make_synthetic_libero(
        root / "data", num_tasks=4, episodes_per_task=2, frames_per_episode=12
    )
    # The full scope of every policy federates in tests/loopback/test_paper_standins.py,
    # on the stand-ins of the real checkpoints; the partial scopes here are SmolVLA's.
    return {"data": data, "smolvla": build_tiny_policy("smolvla", root / "smolvla", data)}


def _run(
    assets: dict[str, Path], tmp: Path, policy: str, scope: str, extra: dict | None = None
) -> Path:  # type: ignore[type-arg]
    return run_tiny_federation(assets[policy], assets["data"], tmp, policy, scope, extra)


def _site_manifest(out: Path) -> dict[str, list[int]]:
    meta = json.loads(
        sorted((out / "server" / "checkpoints").glob("round-*"))[-1]
        .joinpath("meta.json")
        .read_text()
    )
    return {t["name"]: t["shape"] for t in meta["manifest"]}


def test_partial_federation_keeps_the_rest_personal(assets, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = _run(assets, tmp_path, "smolvla", "action_head", {"outside_scope": "personal"})
    shared = _site_manifest(out)
    assert all(".lm_expert." in k or "model.vlm_with_expert" not in k for k in shared)
    personal = [
        read_arrays(p) if p.suffix == ".safetensors" else None
        for p in sorted((out / "sites").glob("site-*/personal/personal.safetensors"))
    ]
    assert len(personal) == 2
    a, b = personal
    assert a is not None and b is not None and a.keys() == b.keys()
    assert not set(a) & set(shared)  # the server never sees the personal part
    assert any(not np.array_equal(a[k], b[k]) for k in a)  # each site trained its own


def test_lora_scope_sends_only_the_adapters(assets, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = _run(assets, tmp_path, "smolvla", "lora", {"lora": {"r": 4, "alpha": 8}})
    shared = _site_manifest(out)
    assert shared and all("lora_" in k for k in shared)
    assert (out / "final_policy" / "model.safetensors").exists()
