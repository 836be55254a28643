"""The sites' feature statistics at the server, and the pooled normalizer made of them.

Each site sends, at registration, the statistics of its training shard's features
(``common/featstats.py``: exact moments and a KLL quantile sketch per dimension; never a
frame). The server keeps each site's bytes as sent, in ``stats/sites/<id>.stats``, where
``decent-vla heterogeneity`` reads them, and, under ``data.normalization: pooled`` with
site-owned data, merges them into one normalizer when round 1 opens: ``stats/pooled.json``
(``common/normalizer.py``), sent in every round's plan.

The pool is fixed once made, and a restarted server reads it back: a normalizer that
changed while the rounds ran would change what the global's weights mean. A site that
registers after round 1 opened trains with it; its own statistics are kept (heterogeneity,
its personalized export) but do not enter the pool.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import structlog

from dvla.common import featstats, normalizer
from dvla.common.atomic import write_bytes_atomic
from dvla.common.config import ExperimentConfig, LerobotBackendConfig

log = structlog.get_logger("dvla.server")


@dataclass(frozen=True)
class SiteFeatureStats:
    """A registrant's statistics: the bytes it sent (kept as they are) and their reading."""

    raw: bytes
    summaries: featstats.SiteStats


def registrant_stats(data: bytes) -> SiteFeatureStats | None:
    """A RegisterRequest's feature_stats, decoded and checked (None: it sent none)."""
    from dvla.server.sites import FederationError

    if not data:
        return None
    try:
        return SiteFeatureStats(bytes(data), featstats.decode(data))
    except featstats.FeatureStatsError as err:
        raise FederationError(
            "INVALID_ARGUMENT", "bad_stats", f"the site's feature statistics: {err}"
        ) from None


POOLED_FILE = "pooled.json"
_SITE_FILE = re.compile(r"^(?P<site>[A-Za-z0-9][A-Za-z0-9_.-]{0,63})\.stats$")


def pools_statistics(exp: ExperimentConfig) -> bool:
    """The server pools the statistics the sites send: their data is their own and they
    share one normalizer. (With a split dataset every site reads the dataset's own
    statistics, which are already the pool.)"""
    return exp.data.partitioning.scheme == "site_owned" and exp.data.normalization == "pooled"


def needs_statistics(exp: ExperimentConfig) -> bool:
    """Every site must send statistics: a pooled lerobot normalizer is made of them (the
    numpy test backend has no normalizer and sends none)."""
    return pools_statistics(exp) and isinstance(exp.backend, LerobotBackendConfig)


class FeatureStatsStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.sites_dir = self.root / "sites"
        pooled = self.root / POOLED_FILE
        # Read back as it was written (and checked when it was made).
        self._pooled: bytes | None = pooled.read_bytes() if pooled.exists() else None

    @property
    def pooled(self) -> bytes | None:
        """The pooled normalizer's bytes (common/normalizer.py), once made."""
        return self._pooled

    def put(self, site_id: str, data: bytes) -> None:
        """Keep ``site_id``'s statistics as it sent them (decoded and checked before)."""
        write_bytes_atomic(self.sites_dir / f"{site_id}.stats", data)

    def site_ids(self) -> list[str]:
        if not self.sites_dir.is_dir():
            return []
        found = (_SITE_FILE.match(p.name) for p in self.sites_dir.iterdir())
        return sorted(m["site"] for m in found if m)

    def read(self, site_id: str) -> featstats.SiteStats:
        return featstats.decode((self.sites_dir / f"{site_id}.stats").read_bytes())

    def pool(self, site_ids: list[str]) -> bytes:
        """Merge the named sites' statistics into the pooled normalizer, once: later calls
        return the first pool."""
        if self._pooled is not None:
            return self._pooled
        if not site_ids:
            raise ValueError("no site has sent feature statistics to pool")
        merged = featstats.merge([self.read(s) for s in site_ids])
        data = normalizer.encode(featstats.to_lerobot(merged))
        write_bytes_atomic(self.root / POOLED_FILE, data)
        # The merge itself, features and sketches included: the export builds the global
        # policy's features from it where no dataset is readable.
        write_bytes_atomic(self.root / "pooled.stats", featstats.encode(merged))
        self._pooled = data
        frames = {k: v.count for k, v in merged.items()}
        log.info(
            "stats.pooled",
            sites=site_ids,
            features=sorted(merged),
            frames=max(frames.values(), default=0),
            sha256=normalizer.digest(data)[:16],
        )
        return data
