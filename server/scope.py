"""What the federation's scope is before any site registers.

The experiment, not the first registrant, defines the scope (issue 13): a site that came
first must not decide the manifest or the initial weights for everyone else. The server
knows the scope from one of three sources, in this order:

- ``experiment``: the backend's scope follows from the experiment file alone (the numpy
  backend: seeded tensors), so the server computes the manifest and the initial digest
  (the digest, under dvla-server, on a thread beside the port binding:
  ``server/pending_digest.py``);
- ``pinned``: ``scope_pin`` in the experiment file (manifest digest, tensor and parameter
  counts, and the initial stream digest when known), written by ``decent-vla pin``;
- ``bootstrap-site``: the operator names the one site whose manifest and initial weights
  seed the federation (``dvla-server --bootstrap-site``), logged at start; other sites
  wait (a retryable refusal) until that site has registered.

Without any of them the server refuses to start: it would otherwise trust whoever
connects first.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dvla.common import plugins
from dvla.common.config import ExperimentConfig, NumpyBackendConfig
from dvla.common.numpy_scope import initial_digest, scope_manifest
from dvla.common.tensors import Manifest
from dvla.server.pending_digest import PendingDigest
from dvla.server.sites import FederationError, check_initial, check_manifest


class ScopeUnknown(ValueError):
    """The server cannot learn the scope from the experiment or the command line."""


@dataclass(frozen=True)
class ExpectedScope:
    source: str  # "experiment" | "pinned" | "bootstrap-site"
    manifest: Manifest | None = None  # known tensor by tensor (source "experiment")
    manifest_sha256: str | None = None
    num_tensors: int | None = None
    num_params: int | None = None
    initial_sha256: str | None = None
    bootstrap_site: str | None = None  # the only site that may upload the initial scope
    # initial_sha256 while it is being computed (source "experiment", defer_digest).
    pending: PendingDigest | None = field(default=None, compare=False)

    @property
    def known(self) -> bool:
        """Whether a registrant can be checked before any site has registered."""
        return self.manifest_sha256 is not None

    def wait_initial(self, timeout_s: float | None = None) -> None:
        """Until the initial digest is known (bounded: FederationError past that). Called
        outside the federation's lock, before a registration is checked."""
        if self.pending is not None:
            self.pending.wait(timeout_s)

    def _initial(self) -> str | None:
        """The initial digest registrants are held to (a pending one must be known: a
        registration waited for it; this does not wait)."""
        if self.pending is not None:
            return self.pending.wait(0)
        return self.initial_sha256

    def may_bootstrap(self, site_id: str) -> bool:
        return self.bootstrap_site is None or site_id == self.bootstrap_site

    def check(self, manifest: Manifest, initial_sha256: str, site_id: str) -> None:
        """Refuse a registrant whose scope is not the experiment's (nothing changes)."""
        if not self.known:
            if site_id != self.bootstrap_site:
                raise FederationError(
                    "UNAVAILABLE",
                    "scope_pending",
                    f"the federation's scope comes from bootstrap site {self.bootstrap_site!r}, "
                    "which has not registered yet; retry",
                )
            return
        if self.manifest is not None:
            # Tensor by tensor, naming the first that differs (equal ones share the digest).
            check_manifest(self.manifest, manifest, site_id)
        else:
            self._check_pinned(manifest, site_id)
        want = self._initial()
        if want is not None:
            check_initial(want, initial_sha256, site_id, "the experiment's")

    def _check_pinned(self, manifest: Manifest, site_id: str) -> None:
        got = manifest.digest()
        if (got, len(manifest), manifest.numel) != (
            self.manifest_sha256,
            self.num_tensors,
            self.num_params,
        ):
            raise FederationError(
                "FAILED_PRECONDITION",
                "manifest_mismatch",
                f"site {site_id!r} is refused: its scope manifest ({len(manifest)} tensors, "
                f"{manifest.numel} parameters, digest {got[:16]}...) is not the "
                f"experiment's ({self.num_tensors} tensors, {self.num_params} parameters, "
                f"digest {str(self.manifest_sha256)[:16]}..., {self.source})",
            )

    def check_restored(self, manifest: Manifest, initial_sha256: str, hint: str = "") -> None:
        """A checkpoint resumed under this experiment must hold the experiment's scope;
        ``hint`` is added to the refusal of its initial digest."""
        if self.known and manifest.digest() != self.manifest_sha256:
            raise ValueError(
                f"the checkpoint's scope (digest {manifest.digest()[:16]}...) is not the "
                f"experiment's ({str(self.manifest_sha256)[:16]}..., {self.source}); "
                "resume it with the experiment file it was started with"
            )
        differs = (
            f"the checkpoint started from other initial weights than the experiment pins{hint}; "
            "resume it with the experiment file it was started with"
        )
        if self.pending is not None:  # compared once computed; a mismatch stops the server
            self.pending.expect(initial_sha256, differs)
        elif self.initial_sha256 is not None and initial_sha256 != self.initial_sha256:
            raise ValueError(differs)


def expected_scope(
    exp: ExperimentConfig, bootstrap_site: str | None = None, defer_digest: bool = False
) -> ExpectedScope:
    """The scope as the experiment (and the operator's --bootstrap-site) defines it.

    ``defer_digest``: a seeded scope's initial digest is computed on a thread started
    here (``ExpectedScope.pending``) instead of before this returns."""
    if isinstance(exp.backend, NumpyBackendConfig):
        m = scope_manifest(exp.backend)
        extend = plugins.strategy(exp.fl.strategy.name).scope
        full = extend(m) if extend is not None else m  # a strategy's tensors, at zero
        backend, chunk = exp.backend, exp.transfer.chunk_size_bytes

        def digest() -> str:
            return initial_digest(backend, chunk, full.numel - m.numel)

        pending = None
        if defer_digest:
            what = f"the experiment's {full.numel} parameters"
            pending = PendingDigest(digest, what).start()
        return ExpectedScope(
            "experiment",
            full,
            full.digest(),
            len(full),
            full.numel,
            None if defer_digest else digest(),
            bootstrap_site,
            pending,
        )
    pin = exp.scope_pin
    if pin is not None:
        return ExpectedScope(
            "pinned",
            None,
            pin.manifest_sha256,
            pin.num_tensors,
            pin.num_params,
            pin.initial_sha256,
            bootstrap_site,
        )
    if bootstrap_site is not None:
        return ExpectedScope("bootstrap-site", bootstrap_site=bootstrap_site)
    raise ScopeUnknown(
        f"experiment {exp.name!r} does not define its federated scope, and the server will "
        "not let the first site to register define it: pin it in the experiment file "
        "(`decent-vla pin EXPERIMENT.yaml` writes scope_pin), or name the site whose "
        "weights seed the federation with --bootstrap-site SITE_ID"
    )
