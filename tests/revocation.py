"""A federation's CA for tests: deploy/make-certs.sh's certificates, and CRLs that the
``openssl ca`` command makes from them (a minimal index and config in the CA's folder),
as an operator would (docs/operators.md)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from tests.procs import make_certs


def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


class Authority:
    """OUT/server, OUT/SITE (make-certs.sh) and the CA's revocation database in OUT/ca."""

    def __init__(self, out: Path, *sites: str) -> None:
        self.out = make_certs(out, *sites)
        self.ca = out / "ca"
        (self.ca / "index.txt").write_text("")
        (self.ca / "openssl.cnf").write_text(
            "[ ca ]\ndefault_ca = dvla\n[ dvla ]\ndatabase = index.txt\n"
            "default_md = sha256\ndefault_crl_days = 1\n"
        )

    @property
    def server_dir(self) -> Path:
        return self.out / "server"

    def site_dir(self, site: str) -> Path:
        return self.out / site

    def _ca(self, *args: str) -> None:
        _openssl(
            "ca", "-config", "openssl.cnf", "-cert", "ca.crt", "-keyfile", "ca.key", *args,
            cwd=self.ca,
        )  # fmt: skip

    def revoke(self, site: str) -> None:
        self._ca("-revoke", str(self.site_dir(site) / "site.crt"))

    def crl(self, path: Path, *, expired: bool = False) -> Path:
        """Write the CA's CRL of the sites revoked so far to ``path``."""
        window = ["-crl_lastupdate", "20200101000000Z", "-crl_nextupdate", "20200102000000Z"]
        self._ca("-gencrl", "-out", str(path.resolve()), *(window if expired else []))
        return path


def foreign_crl(out: Path) -> Path:
    """A CRL of another CA (its own key and name): signed, but not by the federation's."""
    out.mkdir(parents=True, exist_ok=True)
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
        "-nodes", "-keyout", "ca.key", "-subj", "/CN=dvla-ca", "-days", "2", "-out", "ca.crt",
        cwd=out,
    )  # fmt: skip
    (out / "index.txt").write_text("")
    (out / "openssl.cnf").write_text(
        "[ ca ]\ndefault_ca = x\n[ x ]\ndatabase = index.txt\ndefault_md = sha256\n"
        "default_crl_days = 1\n"
    )
    _openssl(
        "ca", "-config", "openssl.cnf", "-cert", "ca.crt", "-keyfile", "ca.key",
        "-gencrl", "-out", "crl.pem",
        cwd=out,
    )  # fmt: skip
    return out / "crl.pem"
