"""deploy/prometheus and deploy/grafana: valid for promtool, every alert unit-tested."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
PROM = ROOT / "deploy" / "prometheus"
GRAFANA = ROOT / "deploy" / "grafana"

needs_promtool = pytest.mark.skipif(
    shutil.which("promtool") is None,
    reason="promtool is not installed (apt-get install prometheus; .ci/run installs it)",
)


def promtool(*args: str) -> None:
    r = subprocess.run(["promtool", *args], cwd=PROM, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"promtool {' '.join(args)}:\n{r.stdout}\n{r.stderr}"


@needs_promtool
def test_the_scrape_config_is_valid() -> None:
    promtool("check", "config", "prometheus.yml")


@needs_promtool
def test_the_alert_rules_are_valid() -> None:
    promtool("check", "rules", "alerts.yml")


@needs_promtool
def test_the_alert_unit_tests_pass() -> None:
    promtool("test", "rules", "alerts_test.yml")


def _alerts() -> list[str]:
    groups = yaml.safe_load((PROM / "alerts.yml").read_text())["groups"]
    return [r["alert"] for g in groups for r in g["rules"] if "alert" in r]


def test_every_alert_has_a_firing_and_a_quiet_case() -> None:
    cases = [
        case
        for test in yaml.safe_load((PROM / "alerts_test.yml").read_text())["tests"]
        for case in test.get("alert_rule_test", [])
    ]
    assert len(_alerts()) >= 5
    for alert in _alerts():
        mine = [c for c in cases if c["alertname"] == alert]
        assert any(c.get("exp_alerts") for c in mine), f"{alert}: no case where it fires"
        assert any(not c.get("exp_alerts") for c in mine), f"{alert}: no case where it is quiet"


def test_the_dashboard_uses_the_provisioned_datasource() -> None:
    dash = json.loads((GRAFANA / "dashboards" / "dvla.json").read_text())
    sources = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "dvla.yml").read_text())
    (var,) = [v for v in dash["templating"]["list"] if v["type"] == "datasource"]
    assert var["current"]["value"] in {d["uid"] for d in sources["datasources"]}
    providers = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "dvla.yml").read_text())
    assert providers["providers"][0]["type"] == "file"
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for panel in dash["panels"]:
        assert panel["targets"], panel["title"]
        for t in panel["targets"]:
            assert t["datasource"]["uid"] == "${datasource}", (panel["title"], t["refId"])
