"""The wire format of feature statistics (common/featstats.py's encode and decode).

MAGIC, u16 version, u32 header length, a JSON header (sorted keys, no spaces), then per
feature in header order: mean, m2, min, max as little-endian float64, then its sketches
(KLL's own serialize(), lengths in the header). Features are sorted by name, so the same
statistics always give the same bytes. Version 1; a change of layout is a new version.

The peer is untrusted: every length is checked against the bytes left before it is read,
and a summary is only returned once it holds featstats.check_summary's invariants.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np
from datasketches import kll_doubles_sketch

from dvla.common.featstats import (
    MAX_DIMS,
    MAX_FEATURES,
    MAX_NAME_CHARS,
    MAX_RANK,
    MAX_STATS_BYTES,
    REASON_TOO_LARGE,
    FeatureStatsError,
    FeatureSummary,
    SiteStats,
    check_summary,
    invalid,
)

MAGIC = b"DVFS"
VERSION = 1
_PREFIX = struct.Struct("<4sHI")  # magic, version, header length in bytes
_F64 = np.dtype("<f8")


def encode_stats(stats: SiteStats) -> bytes:
    header: list[dict[str, object]] = []
    body: list[bytes] = []
    for key in sorted(stats):
        s = stats[key]
        check_summary(key, s)
        blobs = [sk.serialize() for sk in s.sketches] if s.sketches is not None else None
        header.append(
            {
                "key": key,
                "dtype": s.dtype,
                "shape": [int(x) for x in s.shape],
                "stats_shape": [int(x) for x in s.mean.shape],
                "names": s.names,
                "count": int(s.count),
                "sketch_bytes": [len(b) for b in blobs] if blobs is not None else None,
            }
        )
        body += [
            np.ascontiguousarray(a, dtype=_F64).tobytes() for a in (s.mean, s.m2, s.min, s.max)
        ]
        body += blobs or []
    head = json.dumps({"features": header}, sort_keys=True, separators=(",", ":")).encode()
    return _PREFIX.pack(MAGIC, VERSION, len(head)) + head + b"".join(body)


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_name(what: str, x: object) -> str:
    if not isinstance(x, str) or not 0 < len(x) <= MAX_NAME_CHARS:
        raise invalid(f"{what} must be a string of 1 to {MAX_NAME_CHARS} characters, got {x!r:.80}")
    return x


def _check_shape(what: str, x: object) -> tuple[int, ...]:
    if not isinstance(x, list) or len(x) > MAX_RANK:
        raise invalid(f"{what} must be a list of at most {MAX_RANK} ints, got {x!r:.80}")
    if not all(_is_int(d) and 1 <= d <= MAX_DIMS for d in x):
        raise invalid(f"{what}: every dim must be an int in 1..{MAX_DIMS}, got {x!r:.80}")
    return tuple(x)


def _parse_header(head: bytes) -> list[dict[str, object]]:
    def no_constants(c: str) -> object:
        raise invalid(f"header holds {c}: values must be finite")

    try:
        doc = json.loads(head.decode("utf-8"), parse_constant=no_constants)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise invalid(f"header is not UTF-8 JSON ({err})") from None
    feats = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(feats, list) or not all(isinstance(f, dict) for f in feats):
        raise invalid('header must be {"features": [ {...}, ... ]}')
    if len(feats) > MAX_FEATURES:
        raise invalid(f"{len(feats)} features, at most {MAX_FEATURES} are accepted")
    return feats


@dataclass(frozen=True)
class _Meta:
    key: str
    dtype: str
    shape: tuple[int, ...]
    stats_shape: tuple[int, ...]
    names: list[str] | None
    count: int
    sketch_bytes: list[int] | None


def _read_meta(f: dict[str, object]) -> _Meta:
    key = _check_name("a feature name", f.get("key"))
    stats_shape = _check_shape(f"{key}: stats_shape", f.get("stats_shape"))
    size = math.prod(stats_shape)
    if size > MAX_DIMS:
        raise invalid(f"{key}: {size} statistics dims, at most {MAX_DIMS}")
    count = f.get("count")
    if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count < 2**53:
        raise invalid(f"{key}: count must be an int >= 1, got {count!r:.40}")
    names, lens = f.get("names"), f.get("sketch_bytes")
    if names is not None and not isinstance(names, list):
        raise invalid(f"{key}: names must be a list or null")
    if lens is not None and (
        not isinstance(lens, list)
        or len(lens) != size
        or not all(_is_int(n) and n > 0 for n in lens)
    ):
        raise invalid(f"{key}: sketch_bytes must list one positive length per dim ({size})")
    return _Meta(
        key=key,
        dtype=_check_name(f"{key}: dtype", f.get("dtype")),
        shape=_check_shape(f"{key}: shape", f.get("shape")),
        stats_shape=stats_shape,
        names=[_check_name(f"{key}: a dim name", x) for x in names] if names is not None else None,
        count=count,
        sketch_bytes=lens,
    )


# KLL's serialized layout (datasketches-cpp kll_sketch_impl.hpp, serial versions 1 and 2):
# preamble ints, serial version, family 15, flags (1 empty, 2 level 0 sorted, 4 single
# item), k (u16), m (u8), a pad byte; a single item follows at once; a full sketch has
# n (u64), min_k (u16), num_levels (u8), a pad byte, the first num_levels level offsets
# (u32; the last level ends at the capacity), min, max, then the items from level 0's
# offset to the capacity.
_KLL_PRE = struct.Struct("<BBBBHBx")
_KLL_FULL = struct.Struct("<QHBx")
_KLL_FAMILY = 15


def check_kll_bytes(blob: bytes) -> None:
    """Refuse KLL bytes whose structure is not a sketch's: datasketches' deserialize takes
    level offsets as they come, and a query on a sketch with a corrupt offset reads out of
    bounds (a peer's two flipped bytes crashed the process: SIGSEGV in get_quantiles)."""
    if len(blob) < _KLL_PRE.size + 8:
        raise ValueError(f"{len(blob)} bytes, shorter than any non-empty KLL sketch")
    pre, ver, family, flags, k, m = _KLL_PRE.unpack_from(blob)
    if family != _KLL_FAMILY or m != 8 or k < 8:
        raise ValueError(f"not a KLL sketch (family {family}, k {k}, m {m})")
    if flags & 4:  # one item, nothing else
        if (pre, ver, len(blob)) != (2, 2, 16) or not math.isfinite(
            struct.unpack_from("<d", blob, 8)[0]
        ):
            raise ValueError("malformed single-item KLL sketch")
        return
    if (pre, ver) != (5, 1) or flags & 1 or len(blob) < 20:
        raise ValueError(f"not a full KLL sketch (preamble {pre}, version {ver}, flags {flags})")
    n, min_k, levels_n = _KLL_FULL.unpack_from(blob, 8)
    items_at = 20 + 4 * levels_n + 16
    if (
        not 1 <= levels_n <= 61
        or not 8 <= min_k <= k
        or items_at > len(blob)
        or (len(blob) - items_at) % 8
    ):
        raise ValueError(f"malformed KLL header ({levels_n} levels, min_k {min_k})")
    offsets = np.frombuffer(blob, dtype="<u4", count=levels_n, offset=20).astype(np.int64)
    items = np.frombuffer(blob, dtype=_F64, offset=items_at)
    ends = np.append(offsets, offsets[0] + items.size)
    sizes = np.diff(ends)
    if (sizes < 0).any():
        raise ValueError("KLL level offsets out of order")
    lo, hi = struct.unpack_from("<dd", blob, items_at - 16)
    if not (np.isfinite(items).all() and math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("KLL items hold NaN or infinity")
    if items.size == 0 or lo > items.min() or hi < items.max():
        raise ValueError("KLL items outside the sketch's own [min, max]")
    if int((sizes * (2 ** np.arange(levels_n, dtype=np.int64))).sum()) != n:
        raise ValueError(f"KLL level weights do not add up to n = {n}")
    for level, (a, b) in enumerate(zip(ends[:-1] - ends[0], ends[1:] - ends[0], strict=True)):
        if (level > 0 or flags & 2) and (np.diff(items[a:b]) < 0).any():
            raise ValueError(f"KLL level {level} is not sorted")


def _read_feature(m: _Meta, body: memoryview, pos: int) -> tuple[FeatureSummary, int]:
    size = math.prod(m.stats_shape)
    need = 4 * 8 * size + sum(m.sketch_bytes or [])
    if pos + need > len(body):
        raise invalid(f"{m.key}: truncated ({len(body) - pos} bytes left, {need} needed)")
    arrays = []
    for _ in range(4):
        raw = np.frombuffer(body[pos : pos + 8 * size], dtype=_F64)
        arrays.append(raw.astype(np.float64).reshape(m.stats_shape))
        pos += 8 * size
    sketches = None
    if m.sketch_bytes is not None:
        sketches = []
        for d, n in enumerate(m.sketch_bytes):
            blob = bytes(body[pos : pos + n])
            try:
                check_kll_bytes(blob)
                sketches.append(kll_doubles_sketch.deserialize(blob))
            except (ValueError, IndexError, RuntimeError, TypeError) as err:
                raise invalid(
                    f"{m.key}: dim {d}: KLL sketch bytes do not deserialize ({err})"
                ) from None
            pos += n
    mean, m2, lo, hi = arrays
    s = FeatureSummary(m.dtype, m.shape, m.names, m.count, mean, m2, lo, hi, sketches)
    check_summary(m.key, s)
    return s, pos


def decode_stats(data: bytes, *, max_bytes: int = MAX_STATS_BYTES) -> SiteStats:
    """``encode``'s bytes back, from an untrusted peer: every bound checked, every failure
    a FeatureStatsError that says what was wrong."""
    if len(data) > max_bytes:
        raise FeatureStatsError(
            f"feature statistics refused: {len(data)} bytes, at most {max_bytes} are accepted",
            REASON_TOO_LARGE,
        )
    if len(data) < _PREFIX.size:
        raise invalid(f"{len(data)} bytes, shorter than the {_PREFIX.size}-byte prefix")
    magic, version, head_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise invalid(f"magic {magic!r}, expected {MAGIC!r} (not dvla feature statistics)")
    if version != VERSION:
        raise invalid(f"format version {version}, this build reads version {VERSION}")
    if _PREFIX.size + head_len > len(data):
        raise invalid(
            f"truncated header ({head_len} bytes announced, {len(data) - _PREFIX.size} left)"
        )
    feats = _parse_header(data[_PREFIX.size : _PREFIX.size + head_len])
    body = memoryview(data)[_PREFIX.size + head_len :]
    out: SiteStats = {}
    pos = 0
    for f in feats:
        meta = _read_meta(f)
        if meta.key in out:
            raise invalid(f"feature {meta.key!r} appears twice")
        out[meta.key], pos = _read_feature(meta, body, pos)
    if pos != len(body):
        raise invalid(f"{len(body) - pos} bytes after the last feature")
    return out
