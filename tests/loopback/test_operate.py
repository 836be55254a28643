"""Probes of real daemons: gRPC health and reflection, /healthz and /readyz."""

from __future__ import annotations

import socket
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

import grpc
import pytest
import yaml
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from tests.procs import start_client, start_server

pytestmark = pytest.mark.loopback


def _config(tmp: Path) -> Path:
    cfg = {
        "name": "operate",
        # 0.5 s a step, 2 steps: the site stays registered long enough to be probed.
        "backend": {"name": "numpy", "shapes": [[64, 16]], "step_time_s": 0.5},
        "data": {"partitioning": {"num_clients": 1}},
        "fl": {"rounds": 1, "local_steps": 2},
        "transfer": {"chunk_size_bytes": 4096},
        "server": {"done_grace_s": 5},
    }
    path = tmp / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def http(address: str, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://{address}{path}", timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def poll(what: str, check: Callable[[], bool], timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_server_health_reflection_and_http_probes(tmp_path: Path, procs: list) -> None:
    server = start_server(_config(tmp_path), tmp_path / "server", tmp_path, extra=["--reflection"])
    procs.append(server)
    channel = grpc.insecure_channel(server.ready["grpc_address"])
    try:
        health = health_pb2_grpc.HealthStub(channel)
        # The ready file is written after the start: by then the health check is SERVING.
        for service in ("", "dvla.v1.Federation"):
            resp = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
            assert resp.status == health_pb2.HealthCheckResponse.SERVING, service
        refl = reflection_pb2_grpc.ServerReflectionStub(channel)
        req = reflection_pb2.ServerReflectionRequest(list_services="")
        (listed,) = list(refl.ServerReflectionInfo(iter([req]), timeout=10))
        names = {s.name for s in listed.list_services_response.service}
        assert {"dvla.v1.Federation", "grpc.health.v1.Health"} <= names
    finally:
        channel.close()
    metrics = server.ready["metrics_address"]
    assert http(metrics, "/healthz") == (200, "ok\n")
    assert http(metrics, "/readyz") == (200, "serving\n")
    code, body = http(metrics, "/metrics")
    assert code == 200 and "dvla_server_rounds_completed_total 0.0" in body.splitlines()

    site = start_client(server.ready["grpc_address"], "site-0", tmp_path / "site-0", tmp_path)
    procs.append(site)
    site_metrics = site.ready["metrics_address"]
    assert http(site_metrics, "/healthz")[0] == 200
    poll("the site to register", lambda: http(site_metrics, "/readyz")[0] == 200)
    assert http(site_metrics, "/readyz") == (200, "registered with the server\n")
    assert site.wait(timeout=120) == 0, site.tail()
    assert server.wait(timeout=60) == 0, server.tail()


def test_no_reflection_without_the_flag(tmp_path: Path, procs: list) -> None:
    server = start_server(_config(tmp_path), tmp_path / "server", tmp_path)
    procs.append(server)
    with grpc.insecure_channel(server.ready["grpc_address"]) as channel:
        refl = reflection_pb2_grpc.ServerReflectionStub(channel)
        req = reflection_pb2.ServerReflectionRequest(list_services="")
        with pytest.raises(grpc.RpcError) as err:
            list(refl.ServerReflectionInfo(iter([req]), timeout=10))
        assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_a_site_that_cannot_reach_its_server_is_live_but_not_ready(
    tmp_path: Path, procs: list
) -> None:
    with socket.socket() as s:  # a port nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        dead = f"127.0.0.1:{s.getsockname()[1]}"
    site = start_client(dead, "site-0", tmp_path / "site-0", tmp_path)
    procs.append(site)
    metrics = site.ready["metrics_address"]
    assert http(metrics, "/healthz") == (200, "ok\n")
    code, body = http(metrics, "/readyz")
    assert (code, body) == (503, "fetching the experiment and building the policy backend\n")
