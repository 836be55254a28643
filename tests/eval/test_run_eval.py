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

    # The synthetic dataset's tasks are no LIBERO tasks: --tasks scores site-0's model on
    # other tasks, so the results go to --out, never to the personalized round-1/site-0.
    elsewhere = run_dir.parent / "site-0-elsewhere"
    r = decent_vla("eval", str(run_dir), "--site", "site-0", *common, "--out", str(elsewhere))
    assert r.returncode == 0, r.stderr[-3000:]
    assert not (out / "site-0" / "results.json").exists()
    site = json.loads((elsewhere / "results.json").read_text())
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


def _with_libero_partition(run: Path, dest: Path) -> Path:
    """A copy of ``run`` whose partition names LIBERO tasks: site-0 owns libero_spatial
    tasks 0 and 2, site-1 tasks 1 and 3 (the synthetic dataset's names are no LIBERO's)."""
    import shutil

    from dvla.common.config import PartitionConfig
    from dvla.common.partition import EpisodeInfo, partition
    from dvla.eval.tasks import suite_tasks

    shutil.copytree(run, dest)
    names = [language for _, language, _ in suite_tasks("libero_spatial")[:4]]
    cfg = PartitionConfig(scheme="explicit", num_clients=2, clients=[[0, 2], [1, 3]])
    manifest = partition([EpisodeInfo(i, (i,), 10) for i in range(4)], 4, cfg, task_names=names)
    (dest / "partition.json").write_text(manifest.to_json())
    return dest


def test_cross_site_table(libero_ready, run_dir: Path, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from PIL import Image

    from dvla.common.safetensors_flat import read_arrays
    from dvla.eval.command import EvalRequest, resolve
    from dvla.eval.cross_site import CrossSiteRequest, heatmap_size, run_cross_site
    from dvla.eval.results import EpisodeResult

    run = _with_libero_partition(run_dir, tmp_path / "run")
    personal = {
        site: read_arrays(run / "sites" / site / "personal" / "personal.safetensors")
        for site in ("site-0", "site-1")
    }
    key = next(iter(personal["site-0"]))
    home = {"site-0": {0, 2}, "site-1": {1, 3}}
    calls = []

    def stand_in(policy: Path, tasks: str, out: Path) -> list[EpisodeResult]:
        """Instead of LIBERO: a site's own model wins both episodes of its own tasks and
        none elsewhere; the global model wins episode 0 of every task."""
        weights = read_arrays(policy / "model.safetensors")[key]
        whose = [s for s, p in personal.items() if np.allclose(weights, p[key], atol=1e-6)]
        calls.append((whose, tasks, out))
        eps = []
        for item in tasks.split(","):
            suite, _, task = item.partition(":")
            for e in range(2):
                win = int(task) in home[whose[0]] if whose else e == 0
                eps.append(EpisodeResult(suite, int(task), e, win, 5, 0.0, "x"))
        return eps

    doc = run_cross_site(CrossSiteRequest(run, round=1, max_steps=5), score=stand_in)
    out = run / "eval" / "cross-site" / "round-1"
    assert [(c[0], c[2]) for c in calls] == [
        ([], out / "global"), (["site-0"], out / "site-0"), (["site-1"], out / "site-1")
    ]  # fmt: skip
    assert {c[1] for c in calls} == {",".join(f"libero_spatial:{t}" for t in range(4))}
    back = json.loads((out / "cross_site.json").read_text())
    assert back["success"] == {
        "site-0": {"site-0": 1.0, "site-1": 0.0},
        "site-1": {"site-0": 0.0, "site-1": 1.0},
        "global": {"site-0": 0.5, "site-1": 0.5},
    }
    assert back["tasks"] == {
        "site-0": ["libero_spatial:0", "libero_spatial:2"],
        "site-1": ["libero_spatial:1", "libero_spatial:3"],
    }
    assert back["personalized"] == {"site-0": True, "site-1": True}
    assert back["episodes_per_task"] == "2" and back["max_steps"] == 5
    assert "2 episodes per task < 10" in back["partial"]
    assert doc["paths"]["png"] == str(out / "cross_site.png")
    md = (out / "cross_site.md").read_text()
    assert "| site-0 | 100.00 | 0.00 |" in md and "| global | 50.00 | 50.00 |" in md
    png = (out / "cross_site.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    with Image.open(out / "cross_site.png") as img:
        img.verify()
    with Image.open(out / "cross_site.png") as img:
        assert img.format == "PNG" and img.size == heatmap_size(2)
    # Nothing landed among the personalized results that Table III pools.
    assert not list((run / "eval").glob("round-*/site-*/results.json"))

    # --site with another site's tasks is a cross-site evaluation: refused before any
    # export, with what the site's own tasks are; its own tasks are fine.
    with pytest.raises(ValueError, match=r"not site-0's own .*libero_spatial:1.*--cross-site"):
        resolve(EvalRequest(target=run, round=1, site="site-0", tasks="libero_spatial:1"))
    own = resolve(EvalRequest(target=run, round=1, site="site-0", tasks="libero_spatial:2"))
    assert own.selection == {"libero_spatial": {2}} and own.out == run / "eval/round-1/site-0"
