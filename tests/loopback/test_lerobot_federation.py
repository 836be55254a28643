"""Real lerobot policies federated by real daemons: `decent-vla run` on tiny models."""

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
    out = {"data": data}
    for policy in ("smolvla", "pi05", "groot"):
        out[policy] = build_tiny_policy(policy, root / policy, data)
    return out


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


@pytest.mark.parametrize("policy", ["smolvla", "pi05", "groot"])
def test_two_sites_federate_the_full_scope(assets, tmp_path: Path, policy: str) -> None:  # type: ignore[no-untyped-def]
    from lerobot.policies.factory import get_policy_class

    from dvla.client.backends.lerobot_sidecar import build_context

    out = _run(assets, tmp_path, policy, "full")
    rows = [json.loads(x) for x in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2]
    assert all(r["num_sites"] == 2 and np.isfinite(r["train_loss"]) for r in rows)
    # The sites got their share from the server (decent-vla run gives them no --partition),
    # and each one's FedAvg weight is its shard: its partition entry's train frames.
    part = json.loads((out / "partition.json").read_text())
    frames = {c["site_id"]: c["num_train_frames"] for c in part["clients"]}
    assert all({s: v["weight"] for s, v in r["sites"].items()} == frames for r in rows)
    master = read_arrays(out / "server" / "checkpoints" / "round-000002" / "master.safetensors")
    init = read_arrays(out / "server" / "checkpoints" / "round-000000" / "master.safetensors")
    assert master.keys() == init.keys() == _site_manifest(out).keys()
    moved = sum(not np.array_equal(master[k], init[k]) for k in master)
    assert moved > len(master) // 2  # the federation trained most of the scope
    # The exported final policy is a standard lerobot directory, loaded by lerobot alone.
    final = out / "final_policy"
    assert (final / "config.json").exists() and (final / "model.safetensors").exists()
    with build_context(final):
        loaded = get_policy_class(policy).from_pretrained(str(final))
    state = {k: v.float().numpy() for k, v in loaded.state_dict().items()}
    k = next(n for n in master if n in state)
    np.testing.assert_allclose(state[k], master[k], rtol=0, atol=1e-2)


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
