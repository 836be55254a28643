"""`decent-vla eval RUN --round N [--site site-K]`: a federated round, exported and scored."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.procs import decent_vla

pytestmark = [pytest.mark.lerobot, pytest.mark.loopback]


@pytest.fixture(scope="module")
def run_dir(eval_assets, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    tmp = tmp_path_factory.mktemp("run-eval")
    cfg = {
        "name": "eval-run",
        "backend": {
            "name": "lerobot",
            "policy": "smolvla",
            "pretrained": str(eval_assets["smolvla"]),
            "scope": "action_head",
            "outside_scope": "personal",
            "device": "cpu",
            "batch_size": 2,
        },
        "data": {
            "repo_id": str(eval_assets["data"]),
            "partitioning": {"num_clients": 2, "val_fraction": 0.25},
        },
        "fl": {"rounds": 1, "local_steps": 2},
        "eval": {"benchmark": {"suites": ["libero_spatial"]}, "image_size": 64},
        "transfer": {"chunk_size_bytes": 65536},
        "server": {"done_grace_s": 5},
    }
    (tmp / "exp.yaml").write_text(yaml.safe_dump(cfg))
    r = decent_vla("run", str(tmp / "exp.yaml"), "--out", str(tmp / "run"))
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "run"


def test_global_and_personalized_round_eval(libero_ready, run_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from dvla.common.safetensors_flat import read_arrays

    common = [
        "--round",
        "1",
        "--tasks",
        "libero_spatial:0",
        "--episodes",
        "1",
        "--max-steps",
        "3",
        "--quiet",
    ]
    r = decent_vla("eval", str(run_dir), *common)
    assert r.returncode == 0, r.stderr[-3000:]
    out = run_dir / "eval" / "round-1"
    doc = json.loads((out / "results.json").read_text())
    assert doc["round"] == 1 and doc["site"] is None and doc["image_size"] == 64
    assert (out / "policy" / "model.safetensors").is_file()  # exported from the master
    best = json.loads((run_dir / "eval" / "best.json").read_text())
    assert best["best_round"] == 1 and best["rounds"] == {"1": doc["success_overall"]}

    r = decent_vla("eval", str(run_dir), "--site", "site-0", *common)
    assert r.returncode == 0, r.stderr[-3000:]
    site = json.loads((out / "site-0" / "results.json").read_text())
    assert site["site"] == "site-0" and site["round"] == 1
    # The site's model is the global scope plus its own personal part.
    g = read_arrays(out / "policy" / "model.safetensors")
    s = read_arrays(out / "site-0" / "policy" / "model.safetensors")
    personal = read_arrays(run_dir / "sites" / "site-0" / "personal" / "personal.safetensors")
    k = next(iter(personal))
    assert not np.array_equal(g[k], s[k])
    np.testing.assert_allclose(s[k], personal[k], rtol=0, atol=1e-6)

    r = decent_vla("eval", str(run_dir), "--round", "7", "--quiet")
    assert r.returncode != 0 and "available: [0, 1]" in r.stderr


def test_site_tasks_map_to_libero_tasks(libero_ready) -> None:  # type: ignore[no-untyped-def]
    from dvla.eval.tasks import selection_for_instructions, suite_tasks

    goal = suite_tasks("libero_goal")
    picked = [goal[2][1].upper(), goal[5][1] + "."]  # case and final period do not matter
    assert selection_for_instructions(picked, ["libero_goal"]) == {"libero_goal": {2, 5}}
    with pytest.raises(ValueError, match="is no LIBERO task"):
        selection_for_instructions(["put the red bowl on the plate"], ["libero_goal"])
