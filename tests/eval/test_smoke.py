"""`decent-vla eval` end to end: a tiny real SmolVLA in LIBERO, one short episode."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from tests.procs import BIN, child_env

pytestmark = [pytest.mark.lerobot]


def test_smoke_eval_writes_results(libero_ready, eval_assets, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "eval"
    t0 = time.monotonic()
    r = subprocess.run(
        [
            str(BIN / "decent-vla"),
            "eval",
            str(eval_assets["smolvla"]),
            "--tasks",
            "libero_spatial:0",
            "--episodes",
            "1",
            "--max-steps",
            "8",
            "--image-size",
            "128",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=600,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    wall = time.monotonic() - t0
    doc = json.loads((out / "results.json").read_text())
    assert doc["num_episodes"] == 1 and doc["policy_type"] == "smolvla"
    assert doc["success_by_task"].keys() == {"libero_spatial:0"}
    assert 0.0 <= doc["success_overall"] <= 1.0
    (episode,) = doc["episodes"]
    assert episode["steps"] == 8 or episode["success"]  # capped by --max-steps
    assert (episode["episode"], episode["seed"]) == (0, 1000)  # init state 0, lerobot's seed
    assert doc["replan_steps"] == 10 and doc["image_size"] == 128
    assert doc["policy_calls"] == 1  # 8 steps of a 10-step chunk: one replan
    assert "| libero_spatial | 1 |" in (out / "results.md").read_text()
    prom = (out / "metrics.prom").read_text()
    assert 'dvla_eval_success_rate{suite="libero_spatial",variant="base"}' in prom
    # Progress on the terminal and the structured events.
    assert "eval 1/1 episodes" in r.stderr
    events = [json.loads(x)["event"] for x in r.stderr.splitlines() if x.startswith("{")]
    assert {"eval.started", "eval.episode", "eval.done"} <= set(events)
    print(f"smoke eval: {wall:.1f} s wall")


def test_hub_assets_are_preferred_when_present(
    libero_ready,
    tmp_path: Path,  # type: ignore[no-untyped-def]
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dvla.eval import libero_setup

    root = libero_setup.benchmark_root()
    # After `decent-vla setup` the package directory links the asset packages.
    assert libero_setup.resolve_assets(root)[1] in ("libero-package", "asset-packages", "hub-cache")
    hub = tmp_path / "assets"
    for d in libero_setup.ASSET_SUBDIRS:
        (hub / d).mkdir(parents=True)
    monkeypatch.setattr(libero_setup, "HUB_ASSETS", hub)
    bare = tmp_path / "libero"  # a LIBERO package directory without assets
    assert libero_setup.resolve_assets(bare) == (hub, "hub-cache")


def test_fresh_home_imports_libero_without_a_prompt(libero_ready, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    # No config.yaml anywhere and no stdin: LIBERO alone would die with EOFError here.
    env = {**child_env(), "HOME": str(tmp_path), "DVLA_LIBERO_HOME": str(tmp_path / "dvla")}
    env.pop("LIBERO_CONFIG_PATH", None)
    code = (
        "from dvla.eval.libero_setup import prepare_libero; p = prepare_libero(); "
        "from libero.libero import get_libero_path; print(get_libero_path('bddl_files'))"
    )
    r = subprocess.run(
        [str(BIN / "python"), "-c", code],
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "dvla" / "config.yaml").is_file()
    assert r.stdout.strip().endswith("bddl_files")
