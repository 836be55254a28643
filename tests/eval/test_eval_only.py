"""An evaluation-only experiment (eval.only; paper Table I's released pi0.5 row):
`decent-vla run` scores the checkpoint as it is, federates nothing, and the report's
paper tables show it as a run's round 0."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.procs import decent_vla

pytestmark = [pytest.mark.lerobot, pytest.mark.loopback]


def test_a_released_checkpoint_is_scored_without_a_federation(
    eval_assets, libero_ready, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    cfg = {
        "name": "released",
        "backend": {
            "name": "lerobot",
            "policy": "smolvla",
            "pretrained": str(eval_assets["smolvla"]),
            "device": "cpu",
        },
        "data": {"repo_id": str(eval_assets["data"])},
        "eval": {
            "only": True,
            "tasks": "libero_spatial:0",
            "n_episodes_per_task": 1,
            "max_steps": 4,
            "image_size": 128,
        },
    }
    config = tmp_path / "released.yaml"
    config.write_text(yaml.safe_dump(cfg))
    dry = decent_vla("run", str(config), "--dry-run")
    assert dry.returncode == 0 and "evaluation only" in dry.stdout, dry.stderr
    run = tmp_path / "run"
    r = decent_vla("run", str(config), "--out", str(run))
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((run / "eval" / "round-0" / "results.json").read_text())
    assert doc["num_episodes"] == 1 and doc["episodes"][0]["steps"] <= 4
    assert not (run / "server").exists()  # nothing federated
    table = decent_vla("report", str(run), "--paper-table", "I")
    assert table.returncode == 0, table.stderr
    assert "Centralized (released checkpoint) (run)" in table.stdout
