"""Transport security: mutual TLS credentials, and the rule for plaintext.

Mutual TLS is the default; plaintext needs an explicit ``--insecure`` and, on an address
other than loopback, also ``--insecure-remote`` (a federation's server is reachable from
the internet, and a site's delta is its training signal). The file layout is what
``deploy/make-certs.sh`` writes: ``ca.crt`` plus ``server.crt``/``server.key`` for the
server, ``site.crt``/``site.key`` for a site.

gRPC's server credentials take no certificate revocation list, so the server checks each
call's peer certificate against its CRL itself (:class:`Revocations`, read by
``server/admission.py``), with ``cryptography``.
"""

from __future__ import annotations

import argparse
import ipaddress
import shutil
import ssl
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path

import grpc
import structlog
from cryptography import x509

log = structlog.get_logger("dvla.tls")


class TlsError(ValueError):
    pass


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_plaintext(host: str, insecure: bool, insecure_remote: bool, _who: str = "") -> None:
    """Plaintext only when asked for, and off loopback only when forced. The message names
    no daemon: each ``main`` prints its TlsError after its own name (``_who`` is unused)."""
    if not insecure:
        raise TlsError(
            "no --tls-dir given; pass --tls-dir DIR for mutual TLS "
            "(deploy/make-certs.sh makes the files), or --insecure for "
            "plaintext on loopback"
        )
    if not is_loopback(host) and not insecure_remote:
        raise TlsError(
            f"refusing plaintext on the non-loopback address {host!r}: "
            "use --tls-dir DIR, or add --insecure-remote to force it"
        )


def _read(directory: Path, name: str) -> bytes:
    p = directory / name
    try:
        return p.read_bytes()
    except OSError as err:
        raise TlsError(
            f"cannot read {p}: {err.strerror}; --tls-dir must hold ca.crt and "
            "the certificate and key that deploy/make-certs.sh writes"
        ) from None


def ca_certificate(directory: Path) -> bytes:
    """The federation's CA certificate (PEM) of a --tls-dir."""
    return _read(directory, "ca.crt")


def server_credentials(directory: Path) -> grpc.ServerCredentials:
    return grpc.ssl_server_credentials(
        [(_read(directory, "server.key"), _read(directory, "server.crt"))],
        root_certificates=_read(directory, "ca.crt"),
        require_client_auth=True,
    )


def site_credentials(directory: Path) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(
        root_certificates=_read(directory, "ca.crt"),
        private_key=_read(directory, "site.key"),
        certificate_chain=_read(directory, "site.crt"),
    )


def certificate_not_after(cert: Path) -> float:
    """The certificate's notAfter as unix seconds (for the expiry metric and alert).

    ``openssl`` reads the date (deploy/make-certs.sh needs it anyway) and the stdlib
    parses its format.
    """
    openssl = shutil.which("openssl")
    if openssl is None:
        raise TlsError(f"cannot read the expiry of {cert}: openssl is not installed")
    r = subprocess.run(
        [openssl, "x509", "-enddate", "-noout", "-in", str(cert)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    key, _, value = r.stdout.strip().partition("=")
    if r.returncode != 0 or key != "notAfter":
        raise TlsError(f"cannot read the expiry of {cert}: {r.stderr.strip() or r.stdout!r}")
    # openssl prints e.g. "Mar 19 08:15:02 2029 GMT", the format ssl parses.
    return float(ssl.cert_time_to_seconds(value))


def record_certificate_expiry(cert: Path, record: Callable[[float], None]) -> None:
    """Hand the certificate's notAfter to ``record`` (the expiry gauge) and log it. An
    unreadable date costs only the metric: the credentials are loaded (and checked) apart."""
    try:
        not_after = certificate_not_after(cert)
    except TlsError as err:
        log.warning("tls.expiry_unknown", path=str(cert), error=str(err))
        return
    record(not_after)
    days_left = (not_after - time.time()) / 86400
    log.info("tls.certificate", path=str(cert), days_left=round(days_left, 1))


def peer_common_name(context: grpc.ServicerContext) -> str | None:
    """The verified client certificate's CN, or None on a plaintext connection."""
    auth = context.auth_context()
    cn = auth.get("x509_common_name")
    return cn[0].decode() if cn else None


def peer_certificate(context: grpc.ServicerContext) -> bytes | None:
    """The verified client certificate (PEM), or None on a plaintext connection."""
    pem = context.auth_context().get("x509_pem_cert")
    return pem[0] if pem else None


@dataclass(frozen=True)
class RevocationList:
    """A CRL the CA signed and that is still current: the serials it revokes."""

    path: Path
    issuer: bytes  # the CA's subject, DER: a serial is revoked only under its issuer
    serials: frozenset[int]
    next_update: datetime


def _ca_certificates(ca_pem: bytes) -> list[x509.Certificate]:
    try:
        return x509.load_pem_x509_certificates(ca_pem)
    except ValueError as err:
        raise TlsError(f"ca.crt is not a PEM certificate: {err}") from None


def load_crl(path: Path, ca_pem: bytes, now: datetime | None = None) -> RevocationList:
    """The CRL at ``path`` (PEM), checked: signed by the CA of ``ca_pem``, not expired."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise TlsError(f"cannot read the CRL {path}: {err.strerror}") from None
    try:
        crl = x509.load_pem_x509_crl(data)
    except ValueError:
        raise TlsError(
            f"{path} is not a PEM certificate revocation list (-----BEGIN X509 CRL-----); "
            "make it with `openssl ca -gencrl` (docs/howto/deploy-with-tls.md)"
        ) from None
    cas = [c for c in _ca_certificates(ca_pem) if c.subject == crl.issuer]
    if not any(crl.is_signature_valid(c.public_key()) for c in cas):  # type: ignore[arg-type]
        raise TlsError(
            f"the CRL {path} (issuer {crl.issuer.rfc4514_string()!r}) is not signed by the "
            "federation's CA (ca.crt of --tls-dir); sign it with the CA's key"
        )
    now = now or datetime.now(UTC)
    nxt = crl.next_update_utc
    if nxt is None:
        raise TlsError(f"the CRL {path} has no nextUpdate; make it with -crldays")
    if nxt <= now:
        raise TlsError(
            f"the CRL {path} expired at {nxt.isoformat()} (its nextUpdate); "
            "issue a fresh one with `openssl ca -gencrl`"
        )
    return RevocationList(
        path, crl.issuer.public_bytes(), frozenset(r.serial_number for r in crl), nxt
    )


@lru_cache(maxsize=4096)
def certificate_serial(pem: bytes) -> tuple[bytes, int]:
    """A certificate's issuer (DER) and serial number; cached: every call presents one."""
    cert = x509.load_pem_x509_certificate(pem)
    return cert.issuer.public_bytes(), cert.serial_number


class Revocations:
    """The CRL in force (``--tls-crl``): read at startup, swapped whole on reload, and
    kept when a reload finds a bad file."""

    def __init__(self, path: Path, ca_pem: bytes) -> None:
        self.path = path
        self.ca_pem = ca_pem
        self._lock = threading.Lock()  # one reload at a time; readers take the reference
        self.current = self._load()

    def _load(self) -> RevocationList:
        crl = load_crl(self.path, self.ca_pem)
        log.info(
            "tls.crl_loaded",
            path=str(crl.path),
            revoked_serials=len(crl.serials),
            next_update=crl.next_update.isoformat(),
        )
        return crl

    def reload(self) -> RevocationList:
        """Read the file again; raise TlsError (keeping the list in force) if it is bad."""
        with self._lock:
            self.current = self._load()
            return self.current

    def revoked(self, cert_pem: bytes) -> int | None:
        """The certificate's serial when the CRL in force revokes it, else None."""
        crl = self.current
        issuer, serial = certificate_serial(cert_pem)
        return serial if issuer == crl.issuer and serial in crl.serials else None


def add_transport_args(p: argparse.ArgumentParser, *, files: str, identity: str, peer: str) -> None:
    """--tls-dir / --insecure / --insecure-remote, the same on both daemons."""
    p.add_argument(
        "--tls-dir", help=f"mutual TLS: ca.crt, {files} (deploy/make-certs.sh); {identity}"
    )
    p.add_argument(
        "--insecure", action="store_true", help=f"plaintext {peer} on loopback (no site identity)"
    )
    p.add_argument(
        "--insecure-remote",
        action="store_true",
        help=f"with --insecure: allow plaintext {peer} off loopback",
    )
