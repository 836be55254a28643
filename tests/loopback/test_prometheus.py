"""A real Prometheus scraping a real federation: the alert rules load and evaluate, the
rounds counter reads back through the query API, and every Grafana panel query of
deploy/grafana/dashboards/dvla.json parses and returns series (Grafana itself is not
installed, so its queries run against the Prometheus that it would ask)."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import pytest
import yaml

from dvla.common.chunkwire import federation_stub
from dvla.common.tls import site_credentials
from dvla.v1 import federation_pb2 as pb
from tests.procs import Proc, start_client, start_server

pytestmark = [
    pytest.mark.loopback,
    pytest.mark.skipif(
        shutil.which("prometheus") is None,
        reason="prometheus is not installed (apt-get install prometheus; .ci/run installs it)",
    ),
]
ROOT = Path(__file__).resolve().parents[2]
SITES = ("site-0", "site-1")
# Grafana's $__rate_interval; 30 s spans many 1 s scrapes.
GRAFANA_VARS = {"$__rate_interval": "30s"}


@dataclass
class Run:
    prom: str  # Prometheus HOST:PORT
    daemons: list[Proc]
    prom_proc: subprocess.Popen[bytes]
    prom_log: Path

    def tails(self) -> str:
        prom = self.prom_log.read_text(errors="replace").splitlines()[-30:]
        return "\n".join([*(p.tail(20) for p in self.daemons), "--- prometheus ---", *prom])


def poll(what: str, check: Callable[[], Any], timeout_s: float, tails: Callable[[], str]) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        got = check()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out waiting for {what}\n{tails()}"
        time.sleep(0.2)  # polling Prometheus' API: there is no event to wait on


def api(prom: str, path: str, **params: str) -> dict[str, Any]:
    url = f"http://{prom}{path}?{urllib.parse.urlencode(params)}"
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return dict(json.loads(r.read()))
    except urllib.error.HTTPError as err:  # a bad query: 400 with the parser's error
        return dict(json.loads(err.read()))


def query(prom: str, expr: str) -> list[dict[str, Any]]:
    body = api(prom, "/api/v1/query", query=expr)
    assert body["status"] == "success", (expr, body.get("error"))
    return list(body["data"]["result"])


def _certs(tmp: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    out = tmp / "certs"
    cmd = ["bash", str(ROOT / "deploy/make-certs.sh"), str(out), *SITES]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def _experiment(tmp: Path) -> Path:
    cfg = {
        "name": "prometheus",
        # More rounds than the test waits for: every target is still up while it queries.
        "backend": {"name": "numpy", "shapes": [[64, 32], [32]], "step_time_s": 0.1},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": 500, "local_steps": 2},
        "transfer": {"chunk_size_bytes": 4096, "compression": "zstd_byte_shuffle"},
        "server": {"done_grace_s": 1},
    }
    path = tmp / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _start_daemons(tmp: Path, certs: Path) -> list[Proc]:
    server = start_server(_experiment(tmp), tmp / "server", tmp, tls_dir=certs / "server")
    daemons = [server]
    # The server certificate names localhost / 127.0.0.1, so dial it by that name.
    addr = server.ready["grpc_address"].replace("127.0.0.1", "localhost")
    for s in SITES:
        daemons.append(start_client(addr, s, tmp / s, tmp, ["--tls-dir", str(certs / s)]))
    return daemons


def _prom_config(tmp: Path, daemons: list[Proc]) -> Path:
    server, *sites = daemons
    cfg = {
        "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
        "rule_files": [str(ROOT / "deploy/prometheus/alerts.yml")],
        "scrape_configs": [
            {
                "job_name": "dvla-server",
                "static_configs": [{"targets": [server.ready["metrics_address"]]}],
            },
            {
                "job_name": "dvla-client",
                "static_configs": [
                    {"targets": [p.ready["metrics_address"]], "labels": {"site": p.name}}
                    for p in sites
                ],
            },
        ],
    }
    path = tmp / "prometheus.yml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _free_port() -> int:
    # Prometheus cannot listen on port 0 and report the port, so take a free one and hand
    # it over; another process may grab it in between, hence the caller's retry.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ready(prom: str) -> bool:
    try:
        with urllib.request.urlopen(f"http://{prom}/-/ready", timeout=2) as r:
            return bool(r.status == 200)
    except OSError:
        return False


def _start_prometheus(tmp: Path, config: Path) -> tuple[str, subprocess.Popen[bytes], Path]:
    log = tmp / "prometheus.log"
    for attempt in range(3):
        prom = f"127.0.0.1:{_free_port()}"
        argv = [
            "prometheus",
            f"--config.file={config}",
            f"--storage.tsdb.path={tmp / f'tsdb-{attempt}'}",
            f"--web.listen-address={prom}",
        ]
        with open(log, "ab") as f:
            p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while p.poll() is None and not _ready(prom) and time.monotonic() < deadline:
            time.sleep(0.1)  # polling its readiness endpoint
        if p.poll() is None and _ready(prom):
            return prom, p, log
        p.kill()
        p.wait(timeout=30)
    raise AssertionError("prometheus did not start:\n" + log.read_text(errors="replace")[-3000:])


def _rejected_request(certs: Path, grpc_address: str) -> None:
    """A site using another site's certificate: one stable-reason rejection to chart."""
    addr = grpc_address.replace("127.0.0.1", "localhost")
    with grpc.secure_channel(addr, site_credentials(certs / "site-1")) as channel:
        req = pb.GetExperimentRequest(site_id="site-0", software_version="test")
        with pytest.raises(grpc.RpcError) as err:
            federation_stub(channel).GetExperiment(req, timeout=30)
    assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    tmp = tmp_path_factory.mktemp("prometheus")
    certs = _certs(tmp)
    daemons = _start_daemons(tmp, certs)
    try:
        prom, proc, log = _start_prometheus(tmp, _prom_config(tmp, daemons))
        r = Run(prom, daemons, proc, log)
        try:
            _rejected_request(certs, daemons[0].ready["grpc_address"])
            # Two rounds done, and enough scrapes that the panels' 30 s rates have points.
            ready = "dvla_server_rounds_completed_total >= 2 and on () "
            ready += "count_over_time(dvla_server_rounds_completed_total[30s]) >= 5"
            poll("two rounds and five scrapes", lambda: query(prom, ready), 120, r.tails)
            yield r
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
    finally:
        for p in daemons:
            p.kill()


def test_prometheus_reads_the_rounds_back_from_the_federation(run: Run) -> None:
    (series,) = query(run.prom, "dvla_server_rounds_completed_total")
    assert series["metric"]["job"] == "dvla-server"
    assert float(series["value"][1]) >= 2
    up = {
        (s["metric"]["job"], s["metric"].get("site", "")): s["value"][1]
        for s in query(run.prom, "up")
    }
    assert up == {("dvla-server", ""): "1", **{("dvla-client", s): "1" for s in SITES}}, up
    # Each site's rounds, from its own endpoint, labelled by the scrape config.
    by_site = query(run.prom, "dvla_client_rounds_completed_total")
    assert sorted(s["metric"]["site"] for s in by_site) == list(SITES)


def test_the_alert_rules_load_and_evaluate_cleanly(run: Run) -> None:
    def evaluated() -> list[dict[str, Any]]:
        groups = api(run.prom, "/api/v1/rules")["data"]["groups"]
        rules = [r for g in groups for r in g["rules"]]
        return rules if rules and all(r["health"] != "unknown" for r in rules) else []

    rules = poll("the rules' first evaluation", evaluated, 60, run.tails)
    alerts = yaml.safe_load((ROOT / "deploy/prometheus/alerts.yml").read_text())
    names = {r["alert"] for g in alerts["groups"] for r in g["rules"]}
    assert {r["name"] for r in rules} == names
    assert all(r["health"] == "ok" for r in rules), [(r["name"], r.get("lastError")) for r in rules]
    # A healthy federation, just started: nothing fires.
    firing = [r["name"] for r in rules if r["state"] == "firing"]
    assert firing == [], firing


def _dashboard_targets() -> list[tuple[str, str, str]]:
    dash = json.loads((ROOT / "deploy/grafana/dashboards/dvla.json").read_text())
    out = []
    for panel in dash["panels"]:
        for t in panel["targets"]:
            expr = t["expr"]
            for var, value in GRAFANA_VARS.items():
                expr = expr.replace(var, value)
            assert "$" not in expr, f"{panel['title']}: unknown Grafana variable in {expr}"
            out.append((panel["title"], t["refId"], expr))
    return out


def test_every_dashboard_query_parses_and_returns_series(run: Run) -> None:
    targets = _dashboard_targets()
    assert len(targets) >= 12
    empty = []
    for title, ref, expr in targets:
        if not query(run.prom, expr):
            empty.append(f"{title} [{ref}]: {expr}")
    assert not empty, "queries with no series:\n" + "\n".join(empty)
