"""What a round may fold: updates within the norm bounds, and never a non-finite master.

Every upload is finite chunk by chunk (``server/uploads.py``), but a finite update can
still be far too large: the largest finite bf16 (3.39e38) in every element puts the
master at Inf by round 3 of FedAvg. So before a round is folded:

1. Each update's L2 norm (float64, ``aggregate.update_norms``) is held to
   ``fl.max_update_norm`` and to ``fl.max_update_norm_ratio`` times the median norm of
   the round's other updates (when another with a norm above 0 exists). An update past
   either is left out of the fold: reason ``update_norm``.
2. The fold checks the master and the strategy's state block by block. A fold that
   makes an element NaN or Inf is refused as a whole: the master and the state are put
   back from the round before's checkpoint (on disk: a round folds only onto a
   checkpointed master), and the round is folded again without the sites responsible
   (reason ``nonfinite_fold``). Responsible: each site whose update folded alone (weight
   1) makes the fold non-finite; should none, but the remaining sites together still do,
   the update of largest norm is left out, one at a time, until the fold is finite.
   The checks are trial folds into block-sized copies (nothing is written); they run
   only on this path.

Each site left out is logged (``round.update_excluded``), counted in
``dvla_server_updates_excluded_total{site,reason}`` and in
``dvla_server_updates_rejected_total{reason}``, and named in the round's row of
``rounds.jsonl`` (``excluded``). A round whose every update is left out keeps the master
as it was. What is left is folded as any round is, so a run with the poisoned site left
out ends on the master of a run that never had it.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import structlog

from dvla.common.config import FLConfig
from dvla.server.aggregate import (
    AggregationStats,
    NonFiniteFold,
    SpooledUpdate,
    aggregate,
    fold_is_finite,
    update_norms,
)
from dvla.server.metrics import ServerMetrics
from dvla.server.strategy import Strategy

log = structlog.get_logger("dvla.server")

UPDATE_NORM = "update_norm"
NONFINITE_FOLD = "nonfinite_fold"


@dataclass(frozen=True)
class Exclusion:
    site_id: str
    reason: str  # UPDATE_NORM or NONFINITE_FOLD
    update_norm: float
    detail: str

    def row(self) -> dict[str, object]:
        """Its entry in the round's row of rounds.jsonl."""
        return {"reason": self.reason, "update_norm": self.update_norm, "detail": self.detail}


@dataclass(frozen=True)
class GuardedFold:
    stats: AggregationStats | None  # None: nothing was folded
    folded: list[str]  # the sites folded, in site-id order
    excluded: list[Exclusion]
    # Each update's L2 norm where the guard took them (bounds, clipping), else empty.
    norms: dict[str, float] = field(default_factory=dict)


def norm_violations(
    norms: dict[str, float], max_norm: float | None, max_ratio: float | None
) -> dict[str, str]:
    """The sites whose update norm is past a bound, with what it is past."""
    out = {}
    for site, n in sorted(norms.items()):
        if max_norm is not None and not n <= max_norm:
            out[site] = f"norm {n:.4g} exceeds fl.max_update_norm {max_norm:.4g}"
            continue
        others = [v for s, v in norms.items() if s != site]
        if max_ratio is None or not others:
            continue
        median = statistics.median(others)
        if median > 0 and not n <= max_ratio * median:
            out[site] = (
                f"norm {n:.4g} exceeds fl.max_update_norm_ratio {max_ratio:g} x the median "
                f"{median:.4g} of the round's other updates"
            )
    return out


def _norms(updates: Sequence[SpooledUpdate], numel: int) -> dict[str, float]:
    sites = [u.site_id for u in updates]
    return dict(zip(sites, update_norms(updates, numel), strict=True))


def _needs_norms(fl: FLConfig, n_updates: int) -> bool:
    return (
        fl.clip_update_norm is not None
        or fl.max_update_norm is not None
        or (fl.max_update_norm_ratio is not None and n_updates > 1)
    )


def guarded_fold(
    master: np.ndarray,
    updates: Sequence[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    fl: FLConfig,
    restore: Callable[[], None],
    metrics: ServerMetrics,
    clip_norm: float | None = None,
) -> GuardedFold:
    """Fold round ``round``'s ``updates`` (see the module's docstring); ``restore`` puts
    the master, the state and the strategy's scalars back as the last checkpoint holds
    them. ``clip_norm``: the bound to clip to instead of fl.clip_update_norm (central
    differential privacy's, server/privacy.py)."""
    norms = {}
    if clip_norm is not None or _needs_norms(fl, len(updates)):
        norms = _norms(updates, master.size)
    over = norm_violations(norms, fl.max_update_norm, fl.max_update_norm_ratio)
    excluded = [Exclusion(s, UPDATE_NORM, norms[s], d) for s, d in over.items()]
    kept = sorted((u for u in updates if u.site_id not in over), key=lambda u: u.site_id)
    clip = fl.clip_update_norm if clip_norm is None else clip_norm
    stats = None
    if kept:
        try:
            stats = aggregate(master, kept, strategy, state, round, clip, norms)
        except NonFiniteFold as err:
            log.error("round.fold_refused", round=round, error=str(err))
            restore()
            if not norms:
                norms = _norms(kept, master.size)
            bad = _responsible(master, kept, strategy, state, round, clip, norms)
            excluded += [Exclusion(s, NONFINITE_FOLD, norms[s], d) for s, d in bad.items()]
            kept = [u for u in kept if u.site_id not in bad]
            if kept:
                stats = aggregate(master, kept, strategy, state, round, clip, norms)
    for e in sorted(excluded, key=lambda e: e.site_id):
        log.warning(
            "round.update_excluded",
            round=round,
            site=e.site_id,
            reason=e.reason,
            update_norm=e.update_norm,
            detail=e.detail,
        )
        metrics.updates_excluded.labels(site=e.site_id, reason=e.reason).inc()
        metrics.updates_rejected.labels(reason=e.reason).inc()
    if excluded:
        log.warning(
            "round.refolded",
            round=round,
            folded=[u.site_id for u in kept],
            excluded=sorted(e.site_id for e in excluded),
        )
    return GuardedFold(stats, [u.site_id for u in kept], excluded, norms)


def _responsible(
    master: np.ndarray,
    updates: list[SpooledUpdate],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
    clip: float | None,
    norms: dict[str, float],
) -> dict[str, str]:
    """The sites to leave out so that the fold of the rest is finite (the module's
    docstring: alone non-finite first, then the largest norm one at a time)."""
    out = {}
    for u in updates:
        if not fold_is_finite(master, [u], strategy, state, round, clip, norms):
            out[u.site_id] = "folded alone, its update makes the master non-finite"
    rest = [u for u in updates if u.site_id not in out]
    while rest and not fold_is_finite(master, rest, strategy, state, round, clip, norms):
        worst = max(rest, key=lambda u: (norms[u.site_id], u.site_id))
        out[worst.site_id] = (
            "the others' fold is non-finite with it; its update has the largest norm"
        )
        rest.remove(worst)
    return out
