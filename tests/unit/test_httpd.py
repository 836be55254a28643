"""The operations HTTP endpoint: /metrics, /healthz and /readyz on one port."""

from __future__ import annotations

import gzip
import urllib.error
import urllib.request
from collections.abc import Iterator

import pytest
from prometheus_client import CollectorRegistry, Counter
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4

from dvla.common.httpd import OpsServer, start_ops_server


def get(port: int, path: str) -> tuple[int, str, str]:
    """(status, content type, body) of GET http://127.0.0.1:port/path."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
            return r.status, r.headers["Content-Type"], r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.headers["Content-Type"], err.read().decode()


def scrape(port: int, **headers: str) -> tuple[str, str | None, bytes]:
    """(content type, content encoding, raw body) of GET /metrics with ``headers``."""
    req = urllib.request.Request(f"http://127.0.0.1:{port}/metrics", headers=headers)
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.headers["Content-Type"], r.headers["Content-Encoding"], r.read()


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
    assert code == 200 and ctype == CONTENT_TYPE_PLAIN_0_0_4
    assert "dvla_test_things_total 3.0" in body.splitlines()


def test_metrics_negotiate_openmetrics_and_gzip(served) -> None:  # type: ignore[no-untyped-def]
    httpd, _, registry = served
    Counter("dvla_test_things", "things", registry=registry).inc(3)
    om = "application/openmetrics-text; version=1.0.0"
    ctype, enc, body = scrape(httpd.port, Accept=om)
    assert ctype.startswith(om + ";") and enc is None
    lines = body.decode().splitlines()
    assert lines[-1] == "# EOF" and "dvla_test_things_total 3.0" in lines
    assert "dvla_test_things_created" in body.decode()  # OpenMetrics-only sample

    ctype, enc, zipped = scrape(httpd.port, **{"Accept-Encoding": "gzip"})
    plain = scrape(httpd.port)
    assert ctype == CONTENT_TYPE_PLAIN_0_0_4 and enc == "gzip"
    assert zipped[:2] == b"\x1f\x8b" and gzip.decompress(zipped) == plain[2]
    assert plain[:2] == (CONTENT_TYPE_PLAIN_0_0_4, None) and b"# EOF" not in plain[2]
    # Prometheus's own scrape: both at once.
    _, enc, zipped = scrape(
        httpd.port, Accept=om + ";q=0.6,text/plain;q=0.5", **{"Accept-Encoding": "gzip"}
    )
    assert enc == "gzip" and gzip.decompress(zipped).endswith(b"# EOF\n")
    # name[] restricts the exposition, as prometheus_client's handler does.
    Counter("dvla_test_other", "other", registry=registry).inc()
    only = get(httpd.port, "/metrics?name[]=dvla_test_other_total")[2]
    assert "dvla_test_other_total 1.0" in only and "dvla_test_things" not in only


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
