"""The normalizer a round's plan carries: lerobot's statistics, as bytes on the wire.

lerobot's normalizer reads ``{feature: {stat: array}}`` (``mean``, ``std``, ``min``,
``max``, ``count`` and the quantiles ``q01`` .. ``q99``). When the sites' data stays with
them (``data.partitioning.scheme: site_owned``) the server pools their statistics
(``common/featstats.py``) into one such dict and sends it in each ``RoundPlan``; the site
hot-swaps it into its pre- and post-processor (``lerobot.processor.hotswap_stats``).

The encoding is canonical JSON (sorted keys, float lists with their shapes), so that one
normalizer has one digest: the site logs it, the server's ``stats/pooled.json`` holds the
same text, and a site swaps only when the digest changes. The bytes come from the server,
an authenticated peer, but they are still checked like any peer input: bounded size,
known stat names, finite values, shapes that match their element counts.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping

import numpy as np

MAX_NORMALIZER_BYTES = 1024 * 1024
MAX_FEATURES = 256
MAX_ELEMENTS = 65536
# lerobot's statistics (lerobot.datasets.compute_stats, DEFAULT_QUANTILES).
STAT_NAMES = frozenset({"mean", "std", "min", "max", "count", "q01", "q10", "q50", "q90", "q99"})

Stats = dict[str, dict[str, np.ndarray]]


class NormalizerError(ValueError):
    """A normalizer that cannot be used; the message says what is wrong."""


def encode(stats: Mapping[str, Mapping[str, np.ndarray]]) -> bytes:
    """Canonical JSON of ``stats``: ``{feature: {stat: {"shape": [...], "values": [...]}}}``."""
    doc = {
        feature: {
            name: {
                "shape": list(np.shape(value)),
                "values": [float(x) for x in np.asarray(value, np.float64).ravel()],
            }
            for name, value in sorted(per.items())
        }
        for feature, per in sorted(stats.items())
    }
    return json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def decode(data: bytes, *, max_bytes: int = MAX_NORMALIZER_BYTES) -> Stats:
    """The statistics ``encode`` wrote, as float32 arrays; NormalizerError otherwise."""
    if len(data) > max_bytes:
        raise NormalizerError(f"the normalizer is {len(data)} bytes, over the {max_bytes} bound")
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise NormalizerError(f"the normalizer is not JSON: {err}") from None
    if not isinstance(doc, dict) or len(doc) > MAX_FEATURES:
        raise NormalizerError(
            f"the normalizer must map at most {MAX_FEATURES} feature names to statistics"
        )
    out: Stats = {}
    for feature, per in doc.items():
        if not isinstance(per, dict) or not per:
            raise NormalizerError(f"the normalizer's {feature!r} holds no statistics")
        unknown = sorted(set(per) - STAT_NAMES)
        if unknown:
            raise NormalizerError(
                f"the normalizer's {feature!r} has unknown statistics {unknown}; "
                f"valid: {sorted(STAT_NAMES)}"
            )
        out[feature] = {name: _array(feature, name, entry) for name, entry in per.items()}
    return out


def _array(feature: str, name: str, entry: object) -> np.ndarray:
    where = f"the normalizer's {feature}.{name}"
    if not isinstance(entry, dict) or set(entry) != {"shape", "values"}:
        raise NormalizerError(f"{where} must be {{shape, values}}")
    shape, values = entry["shape"], entry["values"]
    if (
        not isinstance(shape, list)
        or len(shape) > 8
        or not all(isinstance(d, int) and 0 < d <= MAX_ELEMENTS for d in shape)
    ):
        raise NormalizerError(f"{where} has an invalid shape {shape!r}")
    size = math.prod(shape)
    if not isinstance(values, list) or len(values) != size or size > MAX_ELEMENTS:
        raise NormalizerError(f"{where} has {len(values)} values for shape {shape}")
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        raise NormalizerError(f"{where} holds a value that is not a finite number")
    array = np.asarray(values, np.float32).reshape(shape)
    if name == "std" and (array < 0).any():
        raise NormalizerError(f"{where} is negative")
    return array
