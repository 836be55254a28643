"""The operations HTTP endpoint: /metrics, /healthz and /readyz on one port."""

from __future__ import annotations

import urllib.error
import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry, Counter
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from dvla.common.httpd import OpsServer, start_ops_server


def get(port: int, path: str) -> tuple[int, str, str]:
    """(status, content type, body) of GET http://127.0.0.1:port/path."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return r.status, r.headers["Content-Type"], r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.headers["Content-Type"], err.read().decode()


class Flag:
    def __init__(self) -> None:
        self.ready = False
        self.broken = False

    def __call__(self) -> tuple[bool, str]:
        if self.broken:
            raise RuntimeError("lock poisoned")
        return (True, "serving") if self.ready else (False, "resuming from checkpoint")


@pytest.fixture
def served() -> Iterator[tuple[OpsServer, Flag, CollectorRegistry]]:
    registry = CollectorRegistry()
    flag = Flag()
    httpd = start_ops_server("127.0.0.1", 0, registry, flag)
    yield httpd, flag, registry
    httpd.shutdown()
    httpd.server_close()


def test_metrics_are_the_registry_in_prometheus_text(served) -> None:  # type: ignore[no-untyped-def]
    httpd, _, registry = served
    Counter("dvla_test_things", "things", registry=registry).inc(3)
    assert httpd.port > 0
    code, ctype, body = get(httpd.port, "/metrics")
    assert code == 200 and ctype == CONTENT_TYPE_LATEST
    assert "dvla_test_things_total 3.0" in body.splitlines()


def test_readyz_follows_the_readiness_callable_and_healthz_does_not(served) -> None:  # type: ignore[no-untyped-def]
    httpd, flag, _ = served
    assert get(httpd.port, "/healthz")[::2] == (200, "ok\n")
    assert get(httpd.port, "/readyz")[::2] == (503, "resuming from checkpoint\n")
    flag.ready = True
    assert get(httpd.port, "/readyz")[::2] == (200, "serving\n")
    assert get(httpd.port, "/readyz?verbose=1")[0] == 200
    flag.broken = True  # a failing check is "not ready", with the reason, not a dropped socket
    code, _, body = get(httpd.port, "/readyz")
    assert code == 503 and "readiness check failed: lock poisoned" in body
    assert get(httpd.port, "/healthz")[0] == 200


def test_unknown_paths_are_404_and_name_the_valid_ones(served) -> None:  # type: ignore[no-untyped-def]
    httpd, _, _ = served
    code, _, body = get(httpd.port, "/")
    assert code == 404 and "/metrics" in body and "/readyz" in body
