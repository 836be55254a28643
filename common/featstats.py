"""Federated feature statistics: what a site tells the server about its data, and the pool.

A site summarizes each feature of its training shard (``summarize`` for vectors such as
``action`` and ``observation.state``; ``from_moments`` for cameras, from the dataset's own
``meta/stats.json``) and sends ``encode(...)`` of the summaries at registration. The server
``merge``s the sites' summaries into one normalizer for the global policy (``to_lerobot``)
and, from the same bytes, measures how far apart the sites' distributions are
(``wasserstein``). No frame leaves a site. The bytes' layout is common/featstats_wire.py.

Exactness. count, mean, std, min and max of the pool are exact: moments merge with Chan et
al.'s parallel formula (sum of squared deviations, not of squares, so no cancellation).
Quantiles come from one KLL sketch per flattened dimension (Karnin, Lang, Liberty 2016;
Apache DataSketches), which merges without loss of its guarantee: with ``k = SKETCH_K =
200`` an estimated quantile has a normalized rank within ``quantile_rank_error() =
0.0133`` (1.33 %) of the requested one, the empirical 99th percentile of the sketch's
worst rank error over all queries (DataSketches' own figure). Up to ``k`` values the
sketch keeps every value and is exact.

W1 error. ``wasserstein`` integrates ``|Qa(u) - Qb(u)|`` over a midpoint grid of
``W1_GRID`` ranks. A sketch with rank error ``e`` answers rank ``u`` with a data value of
true rank within ``e``, monotone in ``u``: ``Q(phi(u))`` with ``phi`` non-decreasing and
``|phi(u) - u| <= e``. Each jump ``dQ(t)`` of the true quantile function then counts only
for the ``u`` with ``t`` between ``u`` and ``phi(u)``, an interval of length ``<= e``
(monotone ``phi``), so ``integral |Q(phi(u)) - Q(u)| du <= e R`` with ``R = max - min``.
The midpoint rule on monotone quantile functions adds at most ``(Ra + Rb) / W1_GRID``.
So ``wasserstein_error_bound = ea Ra + eb Rb + (Ra + Rb) / W1_GRID`` per dimension, with
``e = 0.0133`` at k=200 (the same 99 % confidence) and ``e = 1/n`` for a sketch that still
holds every value (one rank of ties). ``R`` makes it loose for heavy tails: a 100-degree
shift of a joint spread over 120 degrees is measured to within 3.3 degrees.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from datasketches import kll_doubles_sketch

SKETCH_K = 200
# lerobot's DEFAULT_QUANTILES (datasets/compute_stats.py): the keys q01 q10 q50 q90 q99
# its QUANTILES / QUANTILE10 normalization modes read.
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
MAX_STATS_BYTES = 4 * 1024 * 1024  # what a peer may send (register request)
MAX_FEATURES = 256
MAX_NAME_CHARS = 128
MAX_RANK = 8
MAX_DIMS = 65536
_F32_MAX = float(np.finfo(np.float32).max)
W1_GRID = 2000  # ranks the W1 integral samples: discretisation (Ra + Rb) / 2000


# Stable reasons, shared by the errors and whatever counts them.
REASON_INVALID = "stats_invalid"
REASON_TOO_LARGE = "stats_too_large"
REASON_MISMATCH = "stats_mismatch"
REASON_UNSKETCHED = "stats_unsketched"


class FeatureStatsError(ValueError):
    """Statistics that cannot be used; ``reason`` is a stable label (``stats_*``)."""

    def __init__(self, message: str, reason: str = REASON_INVALID) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(eq=False)
class FeatureSummary:
    dtype: str  # the dataset feature's dtype: "float32", "image", "video", ...
    shape: tuple[int, ...]  # the dataset feature's shape (info.json), e.g. (6,)
    names: list[str] | None  # info.json's: per dimension of a vector, per axis of a camera
    count: int  # frames
    mean: np.ndarray  # float64, the shape lerobot's stats use ((D,) vectors, (C,1,1) images)
    m2: np.ndarray  # sum of squared deviations from the mean
    min: np.ndarray
    max: np.ndarray
    sketches: list[kll_doubles_sketch] | None  # one per flattened dim; None: moments only

    @property
    def std(self) -> np.ndarray:
        """Population std, as lerobot's compute_stats (np.std, ddof 0)."""
        return np.sqrt(np.maximum(self.m2, 0.0) / self.count)

    @property
    def dims(self) -> int:
        return int(self.mean.size)

    def dim_names(self) -> list[str]:
        """A label per flattened dimension: a vector's ``names``, else ``"0"``, ``"1"``..."""
        if self.names is not None and len(self.shape) == 1 and len(self.names) == self.dims:
            return list(self.names)
        return [str(i) for i in range(self.dims)]


SiteStats = dict[str, FeatureSummary]  # feature name -> summary


def quantile_rank_error(k: int = SKETCH_K) -> float:
    """The normalized rank error of a KLL quantile at ``k`` (0.0133 at 200, 99 % conf.)."""
    return float(kll_doubles_sketch.get_normalized_rank_error(k, False))


def summarize(
    values: npt.ArrayLike,
    *,
    dtype: str = "float32",
    shape: tuple[int, ...] | None = None,
    names: list[str] | None = None,
    k: int = SKETCH_K,
) -> FeatureSummary:
    """Exact moments and one KLL sketch per dimension of one vector feature's frames.

    ``values`` is (N,) or (N, D, ...); the stats take lerobot's shape for it: (1,) for a
    scalar per frame (compute_stats keeps the dim), ``values.shape[1:]`` otherwise.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[0] == 0:
        raise FeatureStatsError(f"no frames to summarize (values of shape {arr.shape})")
    stats_shape = (1,) if arr.ndim == 1 else arr.shape[1:]
    flat = arr.reshape(arr.shape[0], -1)
    if not np.isfinite(flat).all():
        raise FeatureStatsError("values hold NaN or infinity: statistics need finite frames")
    mean = flat.mean(axis=0)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    sketches = []
    for d in range(flat.shape[1]):
        s = kll_doubles_sketch(k)
        s.update(np.ascontiguousarray(flat[:, d]))
        sketches.append(s)
    out = FeatureSummary(
        dtype=dtype,
        shape=tuple(shape) if shape is not None else tuple(stats_shape),
        names=list(names) if names is not None else None,
        count=int(flat.shape[0]),
        mean=np.clip(mean, lo, hi).reshape(stats_shape),  # rounding only
        m2=((flat - mean) ** 2).sum(axis=0).reshape(stats_shape),
        min=lo.reshape(stats_shape),
        max=hi.reshape(stats_shape),
        sketches=sketches,
    )
    check_summary("summarize", out)  # what the peer's decode will check, refused here first
    return out


def from_moments(
    count: int,
    mean: npt.ArrayLike,
    std: npt.ArrayLike,
    min: npt.ArrayLike,  # lerobot's key
    max: npt.ArrayLike,
    *,
    dtype: str,
    shape: tuple[int, ...],
    names: list[str] | None = None,
) -> FeatureSummary:
    """A feature known only by its moments (a camera, from meta/stats.json): no sketches,
    so its pool has exact moments and no quantiles."""
    m = np.asarray(mean, dtype=np.float64)
    arrays = [np.asarray(x, dtype=np.float64).reshape(m.shape) for x in (std, min, max)]
    sd, lo, hi = arrays
    s = FeatureSummary(
        dtype=dtype,
        shape=tuple(shape),
        names=list(names) if names is not None else None,
        count=int(count),
        mean=m,
        m2=sd**2 * int(count),
        min=lo,
        max=hi,
        sketches=None,
    )
    check_summary("from_moments", s)
    return s


def _copy_sketch(s: kll_doubles_sketch) -> kll_doubles_sketch:
    return kll_doubles_sketch.deserialize(s.serialize())


def _merge_feature(key: str, parts: Sequence[FeatureSummary]) -> FeatureSummary:
    first = parts[0]
    for i, p in enumerate(parts[1:], start=1):
        if p.shape != first.shape or p.dtype != first.dtype or p.mean.shape != first.mean.shape:
            raise FeatureStatsError(
                f"feature {key!r}: part 0 has {first.dtype} {list(first.shape)} (stats "
                f"{list(first.mean.shape)}), part {i} has {p.dtype} {list(p.shape)} (stats "
                f"{list(p.mean.shape)}); sites must share a feature's dtype and shape",
                REASON_MISMATCH,
            )
        if p.names is not None and first.names is not None and p.names != first.names:
            raise FeatureStatsError(
                f"feature {key!r}: part 0 names its dims {first.names}, part {i} {p.names}; "
                "a pooled normalizer needs the same joints in the same order",
                REASON_MISMATCH,
            )
    n = sum(p.count for p in parts)
    # Chan et al. for many parts at once: the pooled mean first, then every part's
    # squared deviations plus its count times its mean's offset from the pool's.
    mean = sum((p.count / n) * p.mean for p in parts)
    m2 = sum(p.m2 + p.count * (p.mean - mean) ** 2 for p in parts)
    lo = np.minimum.reduce([p.min for p in parts])
    hi = np.maximum.reduce([p.max for p in parts])
    sketches = None
    if all(p.sketches is not None for p in parts):
        sketches = [_copy_sketch(s) for s in first.sketches or []]
        for p in parts[1:]:
            for acc, s in zip(sketches, p.sketches or [], strict=True):
                acc.merge(s)
    names = next((p.names for p in parts if p.names is not None), None)
    return FeatureSummary(
        dtype=first.dtype,
        shape=first.shape,
        names=list(names) if names is not None else None,
        count=n,
        mean=np.clip(mean, lo, hi),
        m2=np.asarray(m2, dtype=np.float64),
        min=lo,
        max=hi,
        sketches=sketches,
    )


def merge(parts: Sequence[SiteStats]) -> SiteStats:
    """The pool of the sites' statistics over the features every part has (first part's
    order): exact moments; KLL-merged sketches where every part sketched the feature."""
    if not parts:
        raise FeatureStatsError("nothing to merge: no site statistics")
    keys = [k for k in parts[0] if all(k in p for p in parts[1:])]
    return {k: _merge_feature(k, [p[k] for p in parts]) for k in keys}


def quantile_key(q: float) -> str:
    """lerobot's key for a quantile: 0.01 -> "q01" (compute_stats' naming)."""
    return f"q{int(q * 100):02d}"


def to_lerobot(stats: SiteStats) -> dict[str, dict[str, np.ndarray]]:
    """lerobot's stats dict: float32 mean/std/min/max and q01..q99 (sketched features
    only) in the feature's stats shape, count as int64 of shape (1,)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, s in stats.items():
        d: dict[str, np.ndarray] = {
            "mean": s.mean.astype(np.float32),
            "std": s.std.astype(np.float32),
            "min": s.min.astype(np.float32),
            "max": s.max.astype(np.float32),
            "count": np.array([s.count], dtype=np.int64),
        }
        if s.sketches is not None:
            qs = np.array([sk.get_quantiles(list(QUANTILES)) for sk in s.sketches])
            for j, q in enumerate(QUANTILES):
                d[quantile_key(q)] = qs[:, j].reshape(s.mean.shape).astype(np.float32)
        out[key] = d
    return out


def encode(stats: SiteStats) -> bytes:
    """The bytes a site sends (format: common/featstats_wire.py); deterministic."""
    from dvla.common.featstats_wire import encode_stats

    return encode_stats(stats)


def decode(data: bytes, *, max_bytes: int = MAX_STATS_BYTES) -> SiteStats:
    """``encode``'s bytes back, from an untrusted peer: bounded size, feature count (256),
    names (128 chars), rank (8) and dims (65536); count >= 1, finite values, std >= 0,
    min <= mean <= max, sketches that deserialize and hold ``count`` values. Any failure
    is a FeatureStatsError that says what was wrong."""
    from dvla.common.featstats_wire import decode_stats

    return decode_stats(data, max_bytes=max_bytes)


def invalid(msg: str) -> FeatureStatsError:
    return FeatureStatsError(f"feature statistics refused: {msg}", REASON_INVALID)


def check_summary(key: str, s: FeatureSummary) -> None:
    """The invariants any summary holds (a peer's, or one built here)."""
    arrays = (s.mean, s.m2, s.min, s.max)
    if any(a.shape != s.mean.shape for a in arrays):
        raise invalid(f"{key}: mean, m2, min and max must share one shape")
    if not all(np.isfinite(a).all() for a in arrays):
        raise invalid(f"{key}: statistics hold NaN or infinity")
    # lerobot's normalizer is float32: a value past its range would become infinity there.
    if any((np.abs(a) > _F32_MAX).any() for a in (s.mean, s.min, s.max, s.std)):
        raise invalid(f"{key}: statistics beyond float32's range ({_F32_MAX:.3g})")
    if s.count < 1:
        raise invalid(f"{key}: count {s.count}, must be >= 1")
    # info.json's names: one per dimension of a vector (joints), or one per axis of a
    # camera's shape (height, width, channels).
    if s.names is not None and (
        len(s.names) not in (s.dims, len(s.shape))
        or not all(isinstance(x, str) and 0 < len(x) <= MAX_NAME_CHARS for x in s.names)
    ):
        raise invalid(
            f"{key}: names must be None or 1-{MAX_NAME_CHARS}-character strings, one per "
            f"dim ({s.dims}) or per axis of the shape {list(s.shape)}; got {s.names!r:.120}"
        )
    if (s.m2 < 0).any():
        raise invalid(f"{key}: negative variance (std must be >= 0)")
    # A tolerance of rounding: a pooled mean may land an ulp outside [min, max].
    tol = 1e-9 * np.maximum(1.0, np.maximum(np.abs(s.min), np.abs(s.max)))
    if (s.min > s.max).any() or (s.mean < s.min - tol).any() or (s.mean > s.max + tol).any():
        raise invalid(f"{key}: needs min <= mean <= max per dim")
    if s.sketches is None:
        return
    if len(s.sketches) != s.dims:
        raise invalid(f"{key}: {len(s.sketches)} sketches for {s.dims} dims")
    lo, hi = s.min.reshape(-1), s.max.reshape(-1)
    for d, sk in enumerate(s.sketches):
        if sk.n != s.count:
            raise invalid(f"{key}: dim {d}: sketch holds {sk.n} values, count is {s.count}")
        if not lo[d] <= sk.get_min_value() <= sk.get_max_value() <= hi[d]:
            raise invalid(f"{key}: dim {d}: sketch values outside [min, max]")


# -- heterogeneity -----------------------------------------------------------------------


def _sketched_pair(a: FeatureSummary, b: FeatureSummary) -> tuple[list, list]:
    if a.sketches is None or b.sketches is None:
        raise FeatureStatsError("W1 needs both features sketched (vectors)", REASON_UNSKETCHED)
    if len(a.sketches) != len(b.sketches):
        raise FeatureStatsError(
            f"W1 of features with {len(a.sketches)} and {len(b.sketches)} dims", REASON_MISMATCH
        )
    return a.sketches, b.sketches


def wasserstein(a: FeatureSummary, b: FeatureSummary) -> np.ndarray:
    """Per flattened dim, W1 between two sites' distributions from their sketches only:
    the mean of ``|Qa(u) - Qb(u)|`` over W1_GRID midpoint ranks, in the feature's units."""
    sa, sb = _sketched_pair(a, b)
    ranks = list((np.arange(W1_GRID) + 0.5) / W1_GRID)
    return np.array(
        [
            float(
                np.mean(np.abs(np.array(x.get_quantiles(ranks)) - np.array(y.get_quantiles(ranks))))
            )
            for x, y in zip(sa, sb, strict=True)
        ]
    )


def _rank_error(s: kll_doubles_sketch) -> float:
    if s.is_estimation_mode():
        return quantile_rank_error(s.k)
    return 1.0 / s.n  # every value kept: off by at most one rank of ties


def wasserstein_error_bound(a: FeatureSummary, b: FeatureSummary) -> np.ndarray:
    """Per dim: ``ea Ra + eb Rb + (Ra + Rb) / W1_GRID`` (module doc; 99 % confidence)."""
    sa, sb = _sketched_pair(a, b)
    ra = (a.max - a.min).reshape(-1)
    rb = (b.max - b.min).reshape(-1)
    ea = np.array([_rank_error(s) for s in sa])
    eb = np.array([_rank_error(s) for s in sb])
    return ea * ra + eb * rb + (ra + rb) / W1_GRID
