"""Mutual TLS between real daemons: site identity bound to the client certificate."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import yaml

from dvla.common.logs import read_json_events
from dvla.common.tls import certificate_not_after
from tests.procs import BIN, child_env, make_certs, start_client, start_server

pytestmark = pytest.mark.loopback


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"), "site-0", "site-1")


def _config(tmp: Path) -> Path:
    p = tmp / "exp.yaml"
    p.write_text(
        yaml.safe_dump(
            {
                "name": "tls",
                "backend": {"name": "numpy", "shapes": [[50, 20]]},
                "data": {"partitioning": {"num_clients": 2}},
                "fl": {"rounds": 2, "local_steps": 1},
                # A fixed download window: the site dials again once it has the experiment.
                "transfer": {"chunk_size_bytes": 4096, "download_window_bytes": 8 << 20},
                "server": {"done_grace_s": 5},
            }
        )
    )
    return p


def test_federation_over_mutual_tls(certs: Path, tmp_path: Path, procs: list) -> None:
    server = start_server(
        _config(tmp_path), tmp_path / "server", tmp_path, tls_dir=certs / "server"
    )
    procs.append(server)
    # The server certificate names localhost / 127.0.0.1, so dial it by that name.
    addr = server.ready["grpc_address"].replace("127.0.0.1", "localhost")
    sites = [
        start_client(addr, s, tmp_path / s, tmp_path, ["--tls-dir", str(certs / s)])
        for s in ("site-0", "site-1")
    ]
    procs.extend(sites)
    for p in (*sites, server):
        assert p.wait(timeout=120) == 0, p.tail()
    assert "mutual-tls" in server.log.read_text()
    for s in sites:  # over TLS again, with the experiment's window
        redialed = [e for e in read_json_events(s.log) if e.get("event") == "site.redialed"]
        assert [e["download_window_bytes"] for e in redialed] == [8 << 20], s.tail()
    # Each daemon exported its own certificate's notAfter for the expiry alert.
    for who, state, cert in (
        ("server", "server", certs / "server" / "server.crt"),
        *(("client", s, certs / s / "site.crt") for s in ("site-0", "site-1")),
    ):
        lines = (tmp_path / state / "metrics.prom").read_text().splitlines()
        name = f"dvla_{who}_tls_certificate_expiry_timestamp_seconds "
        got = [float(x.removeprefix(name)) for x in lines if x.startswith(name)]
        assert got == [certificate_not_after(cert)], (state, got)


def test_a_site_cannot_act_under_another_sites_id(certs: Path, tmp_path: Path, procs: list) -> None:
    server = start_server(
        _config(tmp_path), tmp_path / "server", tmp_path, tls_dir=certs / "server"
    )
    procs.append(server)
    addr = server.ready["grpc_address"].replace("127.0.0.1", "localhost")
    impostor = start_client(
        addr, "site-0", tmp_path / "x", tmp_path, ["--tls-dir", str(certs / "site-1")]
    )
    procs.append(impostor)
    assert impostor.wait(timeout=60) == 4, impostor.tail()
    log = impostor.log.read_text()
    assert "does not match the client certificate (CN 'site-1')" in log
    plain = start_client(addr, "site-0", tmp_path / "y", tmp_path, ["--retry-budget-s", "3"])
    procs.append(plain)
    assert plain.wait(timeout=60) != 0  # a plaintext site gets no answer from a TLS server


def test_plaintext_is_refused_off_loopback(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            str(BIN / "dvla-server"),
            "--config",
            str(_config(tmp_path)),
            "--listen",
            "0.0.0.0:0",
            "--state-dir",
            str(tmp_path / "s"),
            "--insecure",
        ],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=60,
    )
    assert r.returncode == 2
    assert "refusing plaintext on the non-loopback address '0.0.0.0'" in r.stderr
    r = subprocess.run(
        [
            str(BIN / "dvla-server"),
            "--config",
            str(_config(tmp_path)),
            "--listen",
            "127.0.0.1:0",
            "--state-dir",
            str(tmp_path / "s"),
        ],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=60,
    )
    assert r.returncode == 2 and "--tls-dir DIR for mutual TLS" in r.stderr
