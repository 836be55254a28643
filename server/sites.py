"""The site registry: who registered, with which scope, and whose lease is live."""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass, field

from dvla.common.peer_text import echo
from dvla.common.tensors import Manifest, ManifestMismatch

# Applied with fullmatch: `$` would also match before a trailing newline.
SITE_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def check_site_id(site_id: str) -> None:
    if not SITE_ID_RE.fullmatch(site_id):
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_site_id",
            f"site id {echo(site_id)} is not valid: 1-64 characters of "
            "letters, digits, '_', '.', '-', starting alphanumeric",
        )


class FederationError(Exception):
    """A request the federation refuses.

    ``code`` is the gRPC status name the servicer answers with; ``reason`` is a stable,
    bounded label (the ``reason`` of ``dvla_server_updates_rejected_total``).
    """

    def __init__(self, code: str, reason: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.reason = reason


@dataclass
class Site:
    site_id: str
    token: str
    software_version: str
    backend: str
    supports_proximal: bool
    num_train_samples: int
    last_seen: float
    told_done: bool = False


@dataclass
class SiteRegistry:
    lease_s: float
    sites: dict[str, Site] = field(default_factory=dict)
    # Sites put out of the federation (a revoked certificate), with what they are told:
    # lost to the round at once, as a dead site is once its lease runs out.
    revoked: dict[str, FederationError] = field(default_factory=dict)

    def register(self, site_id: str, now: float, **info: object) -> Site:
        check_site_id(site_id)
        self.revoked.pop(site_id, None)  # admitted again (its certificate is good again)
        site = Site(site_id=site_id, token=secrets.token_hex(16), last_seen=now, **info)  # type: ignore[arg-type]
        self.sites[site_id] = site
        return site

    def revoke(self, site_id: str, err: FederationError) -> bool:
        """End ``site_id``'s session; its next request is answered ``err``. False when it
        had none."""
        self.revoked[site_id] = err
        return self.sites.pop(site_id, None) is not None

    def auth(self, site_id: str, token: str, now: float) -> Site:
        gone = self.revoked.get(site_id)
        if gone is not None:  # a fresh exception: requests of many threads raise it
            raise FederationError(gone.code, gone.reason, str(gone))
        site = self.sites.get(site_id)
        if site is None or not secrets.compare_digest(site.token, token):
            raise FederationError(
                "UNAUTHENTICATED",
                "unknown_session",
                f"site {site_id!r} has no live session on this server "
                "(it restarted, or the site re-registered elsewhere): "
                "register again",
            )
        site.last_seen = now
        return site

    def live(self, now: float) -> list[str]:
        return sorted(s.site_id for s in self.sites.values() if now - s.last_seen <= self.lease_s)

    def is_live(self, site_id: str, now: float) -> bool:
        s = self.sites.get(site_id)
        return s is not None and now - s.last_seen <= self.lease_s


def check_manifest(expected: Manifest, got: Manifest, site_id: str) -> None:
    try:
        expected.check_same(got, ours="the federation", theirs=f"site {site_id!r}")
    except ManifestMismatch as err:
        raise FederationError(
            "FAILED_PRECONDITION",
            "manifest_mismatch",
            f"site {site_id!r} is refused: its scope manifest differs from the round's: {err}",
        ) from None


# The distribution whose plugins a site of the previous version (which declares none)
# has too: its own built-ins.
_BUILTIN_DISTRIBUTION = "decent-vla"


def check_plugins(
    expected: list[dict[str, str]], declared: list[dict[str, str]], site_id: str
) -> None:
    """Refuse a site that runs one of the experiment's plugins (``expected``: strategy,
    policy and codec, as the server has them) at another distribution or version. A site
    that declares none of a built-in is of the previous version, which had only those."""
    have = {(d["kind"], d["name"]): d for d in declared}
    for want in expected:
        got = have.get((want["kind"], want["name"]))
        if got is None and (declared or want["distribution"] != _BUILTIN_DISTRIBUTION):
            got = {"distribution": "nothing", "version": "installed"}
        if got is not None and (got["distribution"], got["version"]) != (
            want["distribution"],
            want["version"],
        ):
            raise FederationError(
                "FAILED_PRECONDITION",
                "plugin_version",
                f"site {site_id!r} is refused: its {want['kind']} {want['name']!r} is "
                f"{got['distribution']} {got['version']}; the server runs "
                f"{want['distribution']} {want['version']}. Install "
                f"{want['distribution']}=={want['version']} at the site",
            )


def check_initial(expected: str, got: str, site_id: str, whose: str) -> None:
    """Refuse a site whose initial scope digest is not ``expected`` (``whose``: the
    federation's, once seeded, or the experiment's)."""
    if got != expected:
        raise FederationError(
            "FAILED_PRECONDITION",
            "initial_mismatch",
            f"site {site_id!r} is refused: it starts from different initial weights "
            f"(scope digest {got[:16]}... vs {whose} {expected[:16]}...); every site must "
            "load the same pretrained checkpoint",
        )
