"""Which sites a round trains on: its pool, its draw and its quorum.

The semantics (docs/explanation/site-sampling.md has them for users, next to Flower's):

- ``min_sites`` M (``fl.min_sites``; default ceil(fraction_fit x num_clients), every site
  at fraction_fit 1.0): no round opens before M sites are live (Flower's
  ``min_available_clients``), and no draw is smaller than M while the pool has M sites
  (Flower's ``min_fit_clients``).
- The pool P of a round: the sites registered and live (lease not run out) at the moment
  it opens, plus any whose upload for it a server restart carried over. A site that
  registers while a round is open is in the pool of the next round that opens.
- The draw: n = min(|P|, max(M, ceil(fraction_fit x |P|))) sites of P. Each site's rank is
  a SHA-256 of (partitioning seed, round, site id), and the n lowest ranks are drawn: the
  same seed, round and pool draw the same sites after a restart, on any numpy, and a site
  joining the pool at the same n either displaces the last-ranked drawn site or changes
  nothing.
- The quorum: min(M, n) uploads. A round closes once every drawn site uploaded, or with
  at least a quorum when the others are lost or its deadline passed (server/rounds.py).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from dvla.common.config import ExperimentConfig, fraction_of


@dataclass(frozen=True)
class Draw:
    """The sites a round trains on, how many it was drawn from, and its quorum."""

    sites: frozenset[str]
    pool_size: int
    quorum: int

    def record(self) -> dict[str, Any]:
        """The draw as ``rounds.jsonl`` rows and the round's ``selected.json`` hold it."""
        return {"drawn": sorted(self.sites), "pool_size": self.pool_size, "quorum": self.quorum}


def draw_size(pool_size: int, fraction: float, min_sites: int) -> int:
    """How many of ``pool_size`` sites a round draws: the fraction rounded up (0.5 of 3
    is 2), at least ``min_sites``, at most the pool."""
    return min(pool_size, max(min_sites, fraction_of(fraction, pool_size)))


def _rank(seed: int, number: int, site_id: str) -> bytes:
    return hashlib.sha256(f"dvla.sample\0{seed}\0{number}\0{site_id}".encode()).digest()


def draw_sites(
    seed: int,
    number: int,
    pool: Iterable[str],
    carried: Iterable[str],
    fraction: float,
    min_sites: int,
) -> Draw:
    """Round ``number``'s draw from ``pool`` (see the module docstring). Sites in
    ``carried`` uploaded for the round before a restart: they are always drawn."""
    kept = set(carried)
    everyone = set(pool) | kept
    n = max(len(kept), draw_size(len(everyone), fraction, min_sites))
    others = sorted(everyone - kept, key=lambda s: _rank(seed, number, s))
    sites = frozenset(kept | set(others[: n - len(kept)]))
    return Draw(sites, len(everyone), min(min_sites, len(sites)))


def draw_round(
    exp: ExperimentConfig, number: int, live: Iterable[str], carried: Iterable[str]
) -> Draw:
    """Round ``number``'s draw under ``exp``'s fl.fraction_fit, fl.min_sites and
    partitioning seed."""
    fl = exp.fl
    return draw_sites(
        exp.data.partitioning.seed, number, live, carried, fl.fraction_fit, exp.min_sites
    )


def reopened_draw(exp: ExperimentConfig, saved: Any, carried: Iterable[str]) -> Draw:
    """The draw a round was opened with, read back from its ``selected.json`` after a
    restart (a list of site ids in files of the previous version). The quorum follows
    the configuration the server restarted with: lowering fl.min_sites is how an operator
    lets a round that lost a site close."""
    if isinstance(saved, list):
        sites, pool_size = set(saved), len(saved)
    else:
        sites, pool_size = set(saved["drawn"]), int(saved["pool_size"])
    sites |= set(carried)
    if not all(isinstance(s, str) for s in sites):
        raise ValueError(f"selected.json lists site ids that are not strings: {saved!r}")
    return Draw(frozenset(sites), max(pool_size, len(sites)), min(exp.min_sites, len(sites)))
