"""Who may join (server/admission.py) and the CRL it checks (common/tls.py), without a
network: openssl-made certificates and CRLs, plain Callers, a fake stream context."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from structlog.testing import capture_logs

from dvla.common.config import ConfigError, parse_config
from dvla.common.tls import Revocations, TlsError, load_crl
from dvla.server.admission import Admission
from dvla.server.caller import Caller
from dvla.server.sites import FederationError, SiteRegistry
from dvla.server.streams import StreamGuard
from tests.revocation import Authority, foreign_crl


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Authority:
    return Authority(tmp_path_factory.mktemp("ca"), "site-0", "site-1")


def _exp(**fl: Any) -> Any:
    return parse_config(
        {
            "name": "adm",
            "backend": {"name": "numpy", "shapes": [[4]]},
            "data": {"partitioning": {"num_clients": 2}},
            "fl": fl,
        }
    )


def _cert(ca: Authority, site: str) -> bytes:
    return (ca.site_dir(site) / "site.crt").read_bytes()


def _caller(ca: Authority | None, site: str) -> Caller:
    cert = _cert(ca, site) if ca else None
    return Caller(f"test:{site}", identity=site if ca else None, certificate=cert)


def _refused(admission: Admission, caller: Caller, site: str) -> FederationError:
    with pytest.raises(FederationError) as err:
        admission.check(caller, site)
    return err.value


def test_the_experiment_names_who_may_join(ca: Authority) -> None:
    # Mutual TLS with neither a partition nor fl.sites: site-0 .. site-K-1.
    tls = Admission.of(_exp(), None, require_identity=True)
    tls.check(_caller(ca, "site-1"), "site-1")
    err = _refused(tls, Caller("x", identity="site-7"), "site-7")
    assert (err.code, err.reason) == ("PERMISSION_DENIED", "site_not_allowed")
    assert "site id 'site-7' is not one of the experiment's sites" in str(err)
    assert "data.partitioning.num_clients: site-0, site-1" in str(err)
    # fl.sites names them, with or without TLS.
    named = Admission.of(_exp(sites=["lab-a", "lab-b"]), None, require_identity=False)
    named.check(Caller("x"), "lab-b")
    assert "fl.sites: lab-a, lab-b" in str(_refused(named, Caller("x"), "site-0"))
    # A partition manifest names them (its entries), over fl.sites' absence.
    part = SimpleNamespace(clients=[SimpleNamespace(site_id="site-0")])
    held = Admission.of(_exp(), part, require_identity=False)  # type: ignore[arg-type]
    assert "the partition manifest: site-0" in str(_refused(held, Caller("x"), "site-1"))
    # Plaintext with no list: no identity to hold anyone to, any valid id.
    Admission.of(_exp(), None, require_identity=False).check(Caller("x"), "anything")


def test_fl_sites_must_name_each_site_once() -> None:
    with pytest.raises(ConfigError, match=r"fl.sites lists 3 ids \(2 distinct\)"):
        _exp(sites=["a", "b", "a"])
    with pytest.raises(ConfigError, match=r"fl\.sites\[1\]: String should match pattern"):
        _exp(sites=["a", "b c"])
    assert "sites" not in _exp().model_dump(mode="json")["fl"]  # hashes of old configs hold


def test_a_revoked_certificate_is_refused_and_the_crl_reloads(
    ca: Authority, tmp_path: Path
) -> None:
    crl = ca.crl(tmp_path / "crl.pem")  # nothing revoked yet
    rev = Revocations(crl, (ca.server_dir / "ca.crt").read_bytes())
    adm = Admission.of(_exp(), None, True, rev)
    out: list[tuple[str, str]] = []
    adm.on_revoke = lambda site, err: out.append((site, err.reason))
    for s in ("site-0", "site-1"):
        adm.check(_caller(ca, s), s)
    # A bad file on reload keeps the list in force, and says so.
    crl.write_text("not a crl\n")
    with capture_logs() as logs:
        adm.reload()
    assert [e["event"] for e in logs] == ["tls.crl_reload_failed"]
    assert logs[0]["kept_revoked_serials"] == 0 and "not a PEM" in logs[0]["error"]
    assert out == []
    ca.revoke("site-1")
    ca.crl(crl)
    with capture_logs() as logs:
        adm.reload()
    assert [(e["event"], e.get("revoked_serials")) for e in logs] == [("tls.crl_loaded", 1)]
    assert out == [("site-1", "certificate_revoked")]  # the admitted site is put out
    err = _refused(adm, _caller(ca, "site-1"), "site-1")
    assert (err.code, err.reason) == ("PERMISSION_DENIED", "certificate_revoked")
    assert f"revoked by the server's CRL {crl}" in str(err)
    adm.check(_caller(ca, "site-0"), "site-0")


def test_a_crl_the_ca_did_not_sign_or_that_expired_is_refused(
    ca: Authority, tmp_path: Path
) -> None:
    ca_pem = (ca.server_dir / "ca.crt").read_bytes()
    with pytest.raises(TlsError, match="is not signed by the federation's CA"):
        load_crl(foreign_crl(tmp_path / "other"), ca_pem)
    with pytest.raises(TlsError, match=r"expired at 2020-01-02T00:00:00\+00:00"):
        load_crl(ca.crl(tmp_path / "old.pem", expired=True), ca_pem)
    good = ca.crl(tmp_path / "good.pem")
    later = load_crl(good, ca_pem).next_update + timedelta(seconds=1)
    with pytest.raises(TlsError, match="expired"):
        load_crl(good, ca_pem, now=later)
    assert load_crl(good, ca_pem, now=datetime.now(UTC)).next_update > datetime.now(UTC)
    with pytest.raises(TlsError, match="cannot read the CRL"):
        load_crl(tmp_path / "missing.pem", ca_pem)


class _Ctx:
    def __init__(self) -> None:
        self.cancelled = 0

    def cancel(self) -> None:
        self.cancelled += 1


def test_a_put_out_site_loses_its_streams_and_its_session() -> None:
    refused: list[str] = []
    guard = StreamGuard(8, first_message_s=5, stall_s=20, on_refuse=refused.append)
    ctx = {k: _Ctx() for k in ("up", "down", "other")}
    for kind, site, c in (
        ("upload", "s1", "up"),
        ("download", "s1", "down"),
        ("upload", "s0", "other"),
    ):
        guard.open(ctx[c], "conn").bind(kind, site)
    assert guard.cut("s1", "certificate_revoked") == 2
    assert [ctx[k].cancelled for k in ("up", "down", "other")] == [1, 1, 0]
    assert refused == ["certificate_revoked"] * 2
    reg = SiteRegistry(lease_s=30)
    site = reg.register("s1", 0.0, software_version="t", backend="b",
                        supports_proximal=False, num_train_samples=1)  # fmt: skip
    assert reg.revoke("s1", FederationError("PERMISSION_DENIED", "certificate_revoked", "gone"))
    with pytest.raises(FederationError) as err:
        reg.auth("s1", site.token, 1.0)  # the next request of its session
    assert err.value.reason == "certificate_revoked" and not reg.is_live("s1", 1.0)
