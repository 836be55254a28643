"""A site's training shard as the site declares it, and the server's checks of it.

A site trains on ``D_k`` of ``n_k`` samples (paper Sec. III); ``n_k`` is its FedAvg
weight. With a benchmark partition (task_round_robin, iid, dirichlet, explicit) the
partition manifest says what each site's share is, so the server refuses a site whose
declared shard differs from its manifest entry: another dataset copy, another split or a
site that would train on the whole dataset all show up as a differing episode digest or
count. With ``site_owned`` every site brings its own dataset; the server cannot know its
episodes, so it checks what the policy depends on instead: the feature names and shapes
the experiment states in ``data.features``. This module imports no server code and no
torch: the site and the server share it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from dvla.common.config import ExperimentConfig
from dvla.common.partition import ClientPartition, PartitionManifest

# Bounds on what a peer may declare (a register request is small; these keep it so).
MAX_FEATURES = 256
MAX_FEATURE_NAME_CHARS = 128
MAX_FEATURE_RANK = 8


def episodes_sha256(episodes: Iterable[int]) -> str:
    """SHA-256 of the sorted episode indices as compact JSON: one value per episode list."""
    text = json.dumps(sorted(int(e) for e in episodes), separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class ShardDeclaration:
    """What a site trains on: its train episodes (digest and count), frames, features."""

    episodes_sha256: str
    num_episodes: int
    num_frames: int
    # Feature name -> shape, as the site's dataset metadata gives them.
    features: Mapping[str, tuple[int, ...]] = field(default_factory=dict)

    @classmethod
    def of(
        cls,
        episodes: Iterable[int],
        num_frames: int,
        features: Mapping[str, Iterable[int]] | None = None,
    ) -> ShardDeclaration:
        eps = sorted(int(e) for e in episodes)
        shapes = {k: tuple(int(d) for d in v) for k, v in (features or {}).items()}
        return cls(episodes_sha256(eps), len(eps), int(num_frames), shapes)


class ShardMismatch(ValueError):
    """A declared shard the experiment refuses; ``reason`` is a stable label."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def expected_of(entry: ClientPartition) -> ShardDeclaration:
    """The shard a site with this manifest entry must declare (its train episodes)."""
    return ShardDeclaration.of(entry.train_episodes, entry.num_train_frames)


def check_partition_matches(manifest: PartitionManifest, exp: ExperimentConfig) -> None:
    """Raise ValueError unless ``manifest`` is the split ``exp``'s partitioning describes."""
    cfg = exp.data.partitioning
    want = {
        "scheme": cfg.scheme,
        "seed": cfg.seed,
        "num_clients": cfg.num_clients,
        "val_fraction": cfg.val_fraction,
    }
    got = {
        "scheme": manifest.scheme,
        "seed": manifest.seed,
        "num_clients": manifest.num_clients,
        "val_fraction": manifest.val_fraction,
    }
    diff = [f"{k} {got[k]!r} (the experiment says {want[k]!r})" for k in want if got[k] != want[k]]
    if diff:
        raise ValueError(
            f"the partition manifest (sha256 {manifest.sha256[:16]}) is not the split of "
            f"experiment {exp.name!r}: {'; '.join(diff)}; regenerate it from the experiment "
            "(decent-vla run writes RUN/partition.json)"
        )


def check_shard(
    exp: ExperimentConfig,
    manifest: PartitionManifest | None,
    site_id: str,
    declared: ShardDeclaration | None,
) -> None:
    """Raise ShardMismatch when ``declared`` is not what the experiment gives ``site_id``."""
    if exp.data.partitioning.scheme == "site_owned":
        _check_features(exp, site_id, declared)
        return
    if manifest is None:
        return  # no dataset split to hold the site to (the numpy test backend)
    try:
        entry = manifest.client(site_id)
    except KeyError as err:
        raise ShardMismatch(
            "shard_mismatch", f"site {site_id!r} is refused: {err.args[0]}"
        ) from None
    want = expected_of(entry)
    if declared is None:
        raise ShardMismatch(
            "shard_mismatch",
            f"site {site_id!r} is refused: it declares no training shard, and the partition "
            f"gives it {want.num_episodes} train episodes ({want.num_frames} frames); "
            "upgrade the site's dvla",
        )
    diff = [
        f"{what} {got} (the partition's: {exp_})"
        for what, got, exp_ in (
            ("episodes", declared.num_episodes, want.num_episodes),
            ("frames", declared.num_frames, want.num_frames),
            ("episode digest", declared.episodes_sha256[:16], want.episodes_sha256[:16]),
        )
        if got != exp_
    ]
    if diff:
        raise ShardMismatch(
            "shard_mismatch",
            f"site {site_id!r} is refused: its training shard differs from its partition "
            f"entry (manifest {manifest.sha256[:16]}): {'; '.join(diff)}. The site must "
            "train on its own share of the experiment's dataset (data.repo_id, the same "
            "copy as the server's partition was made from)",
        )


def _check_features(exp: ExperimentConfig, site_id: str, declared: ShardDeclaration | None) -> None:
    expected = exp.data.features or {}
    if declared is None or declared.num_frames < 1:
        raise ShardMismatch(
            "shard_mismatch",
            f"site {site_id!r} is refused: scheme site_owned needs each site to declare its "
            "own dataset (episodes, frames, features), and it declared none",
        )
    missing = sorted(set(expected) - set(declared.features))
    wrong = [
        f"{k} shape {list(declared.features[k])} (expected {list(v)})"
        for k, v in sorted(expected.items())
        if k in declared.features and tuple(declared.features[k]) != tuple(v)
    ]
    if missing or wrong:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + wrong
        have = ", ".join(sorted(declared.features)) or "none"
        raise ShardMismatch(
            "feature_mismatch",
            f"site {site_id!r} is refused: its dataset does not have the experiment's "
            f"features (data.features): {'; '.join(parts)}; the site's features: {have}",
        )
