"""One experiment file, run by our own runtime and by Flower, ends in the same fp32 master.

The deltas a site sends under Flower are the bytes it sends over gRPC (the task carries
our stream, common/tasks.py) and the fold is ours (server/push.py), so the final master
must be bit-identical, and rounds.jsonl must hold the same per-round figures (timings
aside). Each run is a real `decent-vla run`: Flower's simulation runtime (Ray), and its
deployment runtime (a SuperLink and two SuperNodes on 127.0.0.1).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.procs import decent_vla

pytest.importorskip("flwr", reason="Flower is the .[flower] extra (make install has it)")
pytestmark = pytest.mark.loopback

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tests" / "numpy_2sites.yaml"
# Per-round figures that depend on the clock, not on the federation.
TIMINGS = {"duration_s", "aggregation_s", "broadcast_s", "steps_per_s"}


def experiment(tmp: Path, strategy: dict[str, Any], execution: str, mode: str | None) -> Path:
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["fl"]["strategy"] = strategy
    cfg["fl"]["execution"] = execution
    if mode is not None:
        cfg["fl"]["runtime_mode"] = mode
    path = tmp / f"{execution}-{mode or 'own'}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def run(tmp: Path, strategy: dict[str, Any], execution: str, mode: str | None = None) -> Path:
    out = tmp / f"run-{execution}-{mode or 'own'}"
    r = decent_vla("run", str(experiment(tmp, strategy, execution, mode)), "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def master(out: Path) -> bytes:
    return (out / "server" / "checkpoints" / "round-000003" / "master.safetensors").read_bytes()


def figures(out: Path) -> list[dict[str, Any]]:
    def strip(d: dict[str, Any]) -> dict[str, Any]:
        return {k: strip(v) if isinstance(v, dict) else v for k, v in d.items() if k not in TIMINGS}

    rows = (out / "server" / "rounds.jsonl").read_text().splitlines()
    return [strip(json.loads(x)) for x in rows]


@pytest.mark.parametrize(
    "strategy",
    [{"name": "fedavg"}, {"name": "fedadam", "lr": 0.05}],
    ids=["fedavg", "fedadam"],
)
def test_flower_simulation_matches_local(tmp_path: Path, strategy: dict[str, Any]) -> None:
    local = run(tmp_path, strategy, "local")
    flower = run(tmp_path, strategy, "flower", "simulation")
    assert master(flower) == master(local)
    assert figures(flower) == figures(local)
    assert len(figures(local)) == 3
    summary = json.loads((flower / "summary.json").read_text())
    assert summary["completed"] and summary["rounds_completed"] == 3


def test_flower_deployment_matches_local(tmp_path: Path) -> None:
    strategy = {"name": "fedavg"}
    local = run(tmp_path, strategy, "local")
    flower = run(tmp_path, strategy, "flower", "deployment")
    assert master(flower) == master(local)
    assert figures(flower) == figures(local)
    logs = flower / "logs"
    for name in ("flower-superlink.log", "flower-site-0.log", "flower-site-1.log"):
        assert (logs / name).stat().st_size > 0
    # Everything the run started is gone: the SuperLink and SuperNodes were stopped by PID.
    stopped = [
        json.loads(x)
        for x in (logs / "flower.log").read_text().splitlines()
        if x.startswith("{") and '"flower.stopped"' in x
    ]
    assert sorted(e["process"] for e in stopped) == ["site-0", "site-1", "superlink"]
