"""Central DP through real daemons: the server clips each update and noises the sum, the
run stops before the round that would pass its budget (target_epsilon), says so, and
`decent-vla report` shows the epsilon of every round."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.dp_reference import epsilon
from tests.procs import decent_vla, run_config

pytestmark = pytest.mark.loopback
CONFIGS = Path(__file__).resolve().parents[2] / "configs"

SIGMA, DELTA = 1.2, 1e-5


def test_a_dp_run_stops_before_its_budget(tmp_path: Path) -> None:
    cfg = yaml.safe_load((CONFIGS / "tests" / "numpy_2sites.yaml").read_text())
    cfg["fl"]["rounds"] = 5
    # Between the epsilon of 2 rounds and of 3: the third is refused.
    two, three = (epsilon([1.0] * n, SIGMA, DELTA) for n in (2, 3))
    cfg["privacy"] = {
        "mechanism": "gaussian",
        "clip_norm": 5.0,
        "noise_multiplier": SIGMA,
        "target_delta": DELTA,
        "target_epsilon": (two + three) / 2,
    }
    out = run_config(cfg, tmp_path)
    rows = [json.loads(x) for x in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2]
    assert [r["privacy"]["epsilon"] for r in rows] == pytest.approx(
        [epsilon([1.0], SIGMA, DELTA), two], rel=1e-6
    )
    assert all(r["weighting"] == "uniform" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["rounds_completed"] == 2
    assert "target_epsilon" in summary["stopped_early"], summary
    report = decent_vla("report", str(out))
    assert report.returncode == 0, report.stderr
    assert f"{two:.3g}"[:4] in report.stdout, report.stdout
