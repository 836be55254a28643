"""Who may join: the experiment's own sites, with a certificate the CA has not revoked.

Mutual TLS says only that a peer holds a certificate of the federation's CA. Admission
adds what the experiment knows: the site ids it names (the partition manifest's entries
where the server holds one, else ``fl.sites``, else site-0 .. site-K-1 under mutual TLS),
and the operator's certificate revocation list (``--tls-crl``, reloaded on SIGHUP). Every
request is checked (a refused site learns nothing of the experiment), each refusal with
a stable reason: ``site_not_allowed``, ``certificate_revoked``. Flower keeps an allow-list
of node keys and NVFlare's provisioning names every participant; this is ours.

A site whose certificate a reloaded CRL revokes is put out of the federation at once
(``on_revoke``: its session ends, its streams are cut, the round counts it lost).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

import structlog

from dvla.common.config import ExperimentConfig
from dvla.common.partition import PartitionManifest, experiment_sites
from dvla.common.tls import Revocations, TlsError, certificate_serial
from dvla.server.caller import Caller, check_caller
from dvla.server.sites import FederationError

log = structlog.get_logger("dvla.server")

# Ids a refusal lists of the allowed ones (a federation may have a thousand sites).
_LISTED = 8


def revoked_error(site_id: str, serial: int, crl: str) -> FederationError:
    return FederationError(
        "PERMISSION_DENIED",
        "certificate_revoked",
        f"site {site_id!r} is refused: its client certificate (serial {serial:#x}) is "
        f"revoked by the server's CRL {crl}; ask the federation's operator for a new one",
    )


class Admission:
    def __init__(
        self,
        require_identity: bool,
        allowed: Iterable[str] | None = None,
        source: str = "",
        revocations: Revocations | None = None,
    ) -> None:
        # With mutual TLS a site acts only under the id its certificate names.
        self.require_identity = require_identity
        self.allowed = None if allowed is None else frozenset(allowed)
        self.source = source  # where the allowed ids come from, for the refusal
        self.revocations = revocations
        # Called with each admitted site a reloaded CRL revokes (set by the API).
        self.on_revoke: Callable[[str, FederationError], None] = lambda _s, _e: None
        self._lock = threading.Lock()
        self._serials: dict[str, int] = {}  # the certificate each site was admitted with

    @classmethod
    def of(
        cls,
        exp: ExperimentConfig,
        partition: PartitionManifest | None,
        require_identity: bool,
        revocations: Revocations | None = None,
    ) -> Admission:
        """The experiment's rule. Plaintext carries no identity (any peer may claim any
        id), so there only an explicit list (a partition, ``fl.sites``) is held to."""
        if partition is not None:
            allowed, source = [c.site_id for c in partition.clients], "the partition manifest"
        elif exp.fl.sites is not None:
            allowed, source = list(exp.fl.sites), "fl.sites"
        elif require_identity:
            allowed, source = experiment_sites(exp), "data.partitioning.num_clients"
        else:
            return cls(require_identity, None, "", revocations)
        return cls(require_identity, allowed, source, revocations)

    def check(self, caller: Caller, site_id: str) -> None:
        """Raise FederationError unless ``caller`` may act as ``site_id``."""
        check_caller(caller, site_id, self.require_identity)
        if self.allowed is not None and site_id not in self.allowed:
            listed = sorted(self.allowed)
            names = ", ".join(listed[:_LISTED]) + (
                f", ... ({len(listed)} in all)" if len(listed) > _LISTED else ""
            )
            raise FederationError(
                "PERMISSION_DENIED",
                "site_not_allowed",
                f"site id {site_id!r} is not one of the experiment's sites ({self.source}: "
                f"{names}); a site joins under the id the experiment gives it",
            )
        revocations, cert = self.revocations, caller.certificate
        if revocations is None or cert is None:
            return
        serial = revocations.revoked(cert)
        if serial is not None:
            raise revoked_error(site_id, serial, str(revocations.path))
        _issuer, admitted = certificate_serial(cert)
        with self._lock:
            self._serials[site_id] = admitted

    def reload(self) -> None:
        """Read the CRL again (SIGHUP). A bad file keeps the list in force; sites the new
        one revokes are put out (``on_revoke``)."""
        if self.revocations is None:
            log.info("tls.crl_reload_skipped", why="no --tls-crl given")
            return
        try:
            crl = self.revocations.reload()
        except TlsError as err:
            kept = self.revocations.current
            log.error(
                "tls.crl_reload_failed",
                path=str(kept.path),
                error=str(err),
                kept_revoked_serials=len(kept.serials),
            )
            return
        with self._lock:
            out = {s: n for s, n in self._serials.items() if n in crl.serials}
            for s in out:
                del self._serials[s]
        for site, serial in sorted(out.items()):
            self.on_revoke(site, revoked_error(site, serial, str(crl.path)))
