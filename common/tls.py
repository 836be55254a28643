"""Transport security: mutual TLS credentials, and the rule for plaintext.

Mutual TLS is the default; plaintext needs an explicit ``--insecure`` and, on an address
other than loopback, also ``--insecure-remote`` (a federation's server is reachable from
the internet, and a site's delta is its training signal). The file layout is what
``deploy/make-certs.sh`` writes: ``ca.crt`` plus ``server.crt``/``server.key`` for the
server, ``site.crt``/``site.key`` for a site.
"""

from __future__ import annotations

import argparse
import ipaddress
import shutil
import ssl
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import grpc
import structlog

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


def check_plaintext(host: str, insecure: bool, insecure_remote: bool, who: str) -> None:
    if not insecure:
        raise TlsError(
            f"{who}: no --tls-dir given; pass --tls-dir DIR for mutual TLS "
            "(deploy/make-certs.sh makes the files), or --insecure for "
            "plaintext on loopback"
        )
    if not is_loopback(host) and not insecure_remote:
        raise TlsError(
            f"{who}: refusing plaintext on the non-loopback address {host!r}: "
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

    The ``cryptography`` package is not in the locked environment, so ``openssl`` reads
    the date (deploy/make-certs.sh needs it anyway) and the stdlib parses its format.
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
