"""Fuzz: a registrant's feature statistics (common/featstats.py decode). Mutated bytes are
refused with a FeatureStatsError or give summaries the server can merge and query; nothing
else, and never a crash: a corrupt KLL level offset once made get_quantiles read out of
bounds (SIGSEGV), which is why the wire checks the sketch's structure itself."""

from __future__ import annotations

import struct
from functools import cache

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from dvla.common import featstats as fs


@cache
def _good() -> bytes:
    rng = np.random.default_rng(0)
    return fs.encode(
        {
            "action": fs.summarize(rng.normal(size=(3000, 2))),  # past k: several levels
            "few": fs.summarize(rng.normal(size=40)),  # one level, exact
            "one": fs.summarize(rng.normal(size=1)),  # the single-item layout
        }
    )


EDIT = st.tuples(
    st.integers(0, 10**6),  # where (modulo the length)
    st.sampled_from(["byte", "u32", "nan"]),
    st.integers(0, 2**32 - 1),
)


def _mutate(data: bytes, edits: list[tuple[int, str, int]]) -> bytes:
    b = bytearray(data)
    for where, kind, value in edits:
        at = where % (len(b) - 8)
        if kind == "byte":
            b[at] = value & 0xFF
        elif kind == "u32":
            b[at : at + 4] = struct.pack("<I", value)
        else:
            b[at : at + 8] = struct.pack("<d", float("nan"))
    return bytes(b)


def _last_level_offset() -> list[tuple[int, str, int]]:
    """The crash once seen: the action's first sketch's last level offset past the items."""
    data = _good()
    body = 10 + struct.unpack_from("<4sHI", data)[2]
    sketch = body + 4 * 2 * 8  # after action's mean, m2, min, max (2 dims each)
    levels = data[sketch + 18]
    return [(sketch + 20 + 4 * (levels - 1), "u32", 5000)]


@given(st.lists(EDIT, min_size=1, max_size=4))
@example(_last_level_offset())
def test_mutated_statistics_are_refused_or_usable(edits: list[tuple[int, str, int]]) -> None:
    try:
        stats = fs.decode(_mutate(_good(), edits))
    except fs.FeatureStatsError as err:
        assert err.reason == "stats_invalid" and len(str(err)) < 1000
        return
    pooled = fs.merge([stats, stats])
    fs.to_lerobot(pooled)
    for s in stats.values():
        for d, sketch in enumerate(s.sketches or []):
            q = np.array(sketch.get_quantiles(list(np.linspace(0, 1, 21))))
            assert np.isfinite(q).all()
            assert (q >= s.min.reshape(-1)[d]).all() and (q <= s.max.reshape(-1)[d]).all()
    if len(stats) == 3:
        fs.wasserstein(stats["action"], pooled["action"])
