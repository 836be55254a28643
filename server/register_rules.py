"""What a RegisterRequest must satisfy before the federation reads it.

Every field a registrant declares is bounded here (labels, plugins, the manifest, the
shard), so what the federation stores and logs of a peer is exact and short. The checks
that read the federation's state (scope, plugins, shard against the partition) are the
federation's own (``Federation.register``).
"""

from __future__ import annotations

from collections.abc import Iterator

from dvla.common.peer_text import echo
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import MAX_TENSORS, Manifest, TensorSpec
from dvla.common.wire import DTYPE_FROM_PB, shard_from_pb
from dvla.server.sites import FederationError
from dvla.v1 import federation_pb2 as pb

MAX_LABEL_CHARS = 64  # software_version, backend: free text a site declares
# A site declares the plugins of one experiment: a few (strategy, policy, codec, runtime).
MAX_PLUGINS = 16


def label(value: str, what: str) -> str:
    if len(value) > MAX_LABEL_CHARS or not value.isprintable():
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_metadata",
            f"{what} {echo(value)} is not valid: at most {MAX_LABEL_CHARS} printable characters",
        )
    return value


def registrant_plugins(request: pb.RegisterRequest) -> list[dict[str, str]]:
    """The plugins a registrant declares, each field a bounded label."""
    if len(request.plugins) > MAX_PLUGINS:
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_metadata",
            f"{len(request.plugins)} plugins declared; at most {MAX_PLUGINS}",
        )
    return [
        {
            "kind": label(p.kind, "plugin kind"),
            "name": label(p.name, "plugin name"),
            "distribution": label(p.distribution, "plugin distribution"),
            "version": label(p.version, "plugin version"),
        }
        for p in request.plugins
    ]


def registrant_shard(request: pb.RegisterRequest) -> ShardDeclaration | None:
    """The registrant's declared training shard (None from a site that sends none)."""
    if not request.HasField("shard"):
        return None
    try:
        return shard_from_pb(request.shard)
    except ValueError as err:
        raise FederationError("INVALID_ARGUMENT", "bad_shard", str(err)) from None


def registrant_manifest(request: pb.RegisterRequest) -> Manifest:
    """The registrant's manifest, checked in one pass (count, names, ranks, sizes)."""
    if not 0 < len(request.manifest) <= MAX_TENSORS:
        raise FederationError(
            "INVALID_ARGUMENT",
            "bad_manifest",
            f"manifest lists {len(request.manifest)} tensors; 1..{MAX_TENSORS} are valid",
        )

    def specs() -> Iterator[TensorSpec]:
        for t in request.manifest:
            if t.dtype not in DTYPE_FROM_PB:
                raise ValueError(f"tensor {echo(t.name)} has no valid dtype")
            yield TensorSpec(t.name, tuple(t.shape), DTYPE_FROM_PB[t.dtype])

    try:
        return Manifest.of(specs())
    except ValueError as err:
        raise FederationError("INVALID_ARGUMENT", "bad_manifest", str(err)) from None
