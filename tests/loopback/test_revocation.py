"""Who may join, between real daemons over mutual TLS: the experiment's site ids only, and
no certificate the operator's CRL (openssl-made) revokes, at startup or after a SIGHUP."""

from __future__ import annotations

import signal
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import yaml

from tests.faults.harness import events, membership, round_rows, wait_for
from tests.procs import BIN, Proc, child_env, scrape, start_client, start_server
from tests.revocation import Authority, foreign_crl

pytestmark = pytest.mark.loopback
ROUNDS = 8


@pytest.fixture
def ca(tmp_path: Path) -> Authority:
    # Per test: the mid-run test revokes a certificate in the CA's database.
    return Authority(tmp_path / "certs", "site-0", "site-1", "site-9")


def _config(tmp: Path) -> Path:
    p = tmp / "exp.yaml"
    p.write_text(
        yaml.safe_dump(
            {
                "name": "revocation",
                # A little compute per step, so the rounds outlast the test's SIGHUPs.
                "backend": {"name": "numpy", "shapes": [[64, 32]], "step_time_s": 0.2},
                "data": {"partitioning": {"num_clients": 2}},
                # Quorum 1 of 2; no deadline to close a round by: a round without a
                # revoked site closes because the site is lost.
                "fl": {"rounds": ROUNDS, "local_steps": 2, "min_sites": 1, "round_timeout_s": 600},
                "transfer": {"chunk_size_bytes": 4096},
                "server": {"done_grace_s": 5},
            }
        )
    )
    return p


def _server(ca: Authority, tmp: Path, crl: Path) -> Proc:
    return start_server(
        _config(tmp), tmp / "server", tmp, tls_dir=ca.server_dir, extra=["--tls-crl", str(crl)]
    )


def _site(ca: Authority, server: Proc, site: str, tmp: Path, cert_of: str | None = None) -> Proc:
    # The server certificate names localhost / 127.0.0.1, so dial it by that name.
    addr = server.ready["grpc_address"].replace("127.0.0.1", "localhost")
    tls = ["--tls-dir", str(ca.site_dir(cert_of or site))]
    return start_client(addr, site, tmp / site, tmp, tls)


def _refusal(p: Proc) -> str:
    """The one line a refused site ends with."""
    lines = [x for x in p.log.read_text().splitlines() if x.startswith("dvla-client:")]
    assert len(lines) == 1, p.tail()
    return lines[0]


def test_a_revoked_or_unknown_site_is_refused(ca: Authority, tmp_path: Path, procs: list) -> None:
    ca.revoke("site-1")
    server = _server(ca, tmp_path, ca.crl(tmp_path / "crl.pem"))
    procs.append(server)
    revoked = _site(ca, server, "site-1", tmp_path)
    unknown = _site(ca, server, "site-9", tmp_path)  # a valid certificate, not a site of it
    procs.extend([revoked, unknown])
    assert revoked.wait(timeout=60) == 4, revoked.tail()
    assert unknown.wait(timeout=60) == 4, unknown.tail()
    line = _refusal(revoked)
    assert line.startswith("dvla-client: refused by the server: ") and "site 'site-1'" in line
    assert f"is revoked by the server's CRL {tmp_path / 'crl.pem'}" in line
    assert "site id 'site-9' is not one of the experiment's sites" in _refusal(unknown)
    m = scrape(server.ready["metrics_address"])
    for reason in ("certificate_revoked", "site_not_allowed"):
        assert m[f'dvla_server_updates_rejected_total{{reason="{reason}"}}'] >= 1, reason
    assert [e["revoked_serials"] for e in events(server, "tls.crl_loaded")] == [1]


def test_a_site_revoked_mid_run_is_cut_and_the_round_goes_on(
    ca: Authority, tmp_path: Path, procs: list
) -> None:
    crl = ca.crl(tmp_path / "crl.pem")  # nothing revoked yet
    server = _server(ca, tmp_path, crl)
    procs.append(server)
    # Both at once: with a quorum of 1, the rounds start with the first site that joins.
    with ThreadPoolExecutor(2) as pool:
        sites = list(pool.map(lambda s: _site(ca, server, s, tmp_path), ("site-0", "site-1")))
    procs.extend(sites)
    state = tmp_path / "server"
    wait_for(
        # Then the next round draws both: it has site-0 to go on with once site-1 is out.
        lambda: any(len(r["sites"]) == 2 for r in round_rows(state)),
        120,
        "a round of both sites",
        [server, *sites],
    )
    # A bad CRL on reload: the server keeps the one in force and says so.
    crl.write_text("-----BEGIN X509 CRL-----\ngarbage\n-----END X509 CRL-----\n")
    server.popen.send_signal(signal.SIGHUP)
    wait_for(lambda: events(server, "tls.crl_reload_failed"), 30, "the failed reload", [server])
    ca.revoke("site-1")
    ca.crl(crl)
    server.popen.send_signal(signal.SIGHUP)
    assert sites[1].wait(timeout=60) == 4, sites[1].tail()
    assert "is revoked by the server's CRL" in _refusal(sites[1])
    for p in (sites[0], server):
        assert p.wait(timeout=120) == 0, p.tail(60)
    assert [e["revoked_serials"] for e in events(server, "tls.crl_loaded")] == [0, 1]
    [put_out] = events(server, "site.revoked")
    assert (put_out["site"], put_out["reason"]) == ("site-1", "certificate_revoked")
    members = membership(state)
    assert len(members) == ROUNDS, members  # every round completed, none twice
    assert ["site-0", "site-1"] in members and members[-1] == ["site-0"], members


def test_a_bad_crl_stops_the_server_at_startup(ca: Authority, tmp_path: Path) -> None:
    def serve(crl: Path) -> subprocess.CompletedProcess[str]:
        argv = [str(BIN / "dvla-server"), "--config", str(_config(tmp_path)), "--listen"]
        argv += ["127.0.0.1:0", "--state-dir", str(tmp_path / "s")]
        argv += ["--tls-dir", str(ca.server_dir), "--tls-crl", str(crl)]
        return subprocess.run(argv, capture_output=True, text=True, env=child_env(), timeout=60)

    for crl, why in (
        (ca.crl(tmp_path / "old.pem", expired=True), "expired at 2020-01-02T00:00:00+00:00"),
        (foreign_crl(tmp_path / "other"), "is not signed by the federation's CA"),
    ):
        r = serve(crl)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("dvla-server: the CRL "), r.stderr
        assert why in r.stderr
