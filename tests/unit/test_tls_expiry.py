"""The certificates' notAfter, read for the expiry gauges and alert."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from dvla.client.metrics import ClientMetrics
from dvla.common.tls import TlsError, certificate_not_after, record_certificate_expiry
from dvla.server.metrics import ServerMetrics

ROOT = Path(__file__).resolve().parents[2]
DAYS = 30


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(
        ["bash", str(ROOT / "deploy/make-certs.sh"), str(out), "site-0"],
        check=True,
        capture_output=True,
        env=dict(os.environ, DAYS=str(DAYS)),
    )
    return out


def test_not_after_is_the_validity_make_certs_was_given(certs: Path) -> None:
    for cert in (certs / "server" / "server.crt", certs / "site-0" / "site.crt"):
        left_s = certificate_not_after(cert) - time.time()
        # openssl x509 -days counts from the signing second; allow the test's run time.
        assert DAYS * 86400 - 600 < left_s <= DAYS * 86400, (cert, left_s)


def test_an_unreadable_certificate_says_which_file(tmp_path: Path) -> None:
    bad = tmp_path / "server.crt"
    bad.write_text("not a certificate\n")
    with pytest.raises(TlsError, match=r"cannot read the expiry of .*server\.crt"):
        certificate_not_after(bad)


def test_the_gauges_exist_only_once_a_certificate_is_recorded(certs: Path) -> None:
    name = "dvla_server_tls_certificate_expiry_timestamp_seconds"
    server = ServerMetrics(CollectorRegistry())
    # Plaintext: no series at all, so the expiry alert cannot read a 0 as "expired".
    assert server.registry.get_sample_value(name) is None
    record_certificate_expiry(certs / "server" / "server.crt", server.certificate_expires)
    want = certificate_not_after(certs / "server" / "server.crt")
    assert server.registry.get_sample_value(name) == want

    site = ClientMetrics(CollectorRegistry())
    record_certificate_expiry(certs / "site-0" / "site.crt", site.certificate_expires)
    got = site.registry.get_sample_value("dvla_client_tls_certificate_expiry_timestamp_seconds")
    assert got == certificate_not_after(certs / "site-0" / "site.crt")


def test_an_unreadable_date_costs_only_the_metric(tmp_path: Path) -> None:
    server = ServerMetrics(CollectorRegistry())
    record_certificate_expiry(tmp_path / "missing.crt", server.certificate_expires)
    assert server.tls_certificate_expiry is None
