"""Federated feature statistics: exact pooled moments, bounded quantiles and W1, and a wire
format that refuses what an untrusted peer may send (common/featstats.py)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from dvla.common import featstats as fs
from dvla.common.featstats_wire import MAGIC

JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
EPS = fs.quantile_rank_error()


def _site(rng: np.random.Generator, n: int, shift: float) -> np.ndarray:
    """n frames of a 6-joint arm in degrees, each joint its own shape of distribution."""
    return np.column_stack(
        [
            rng.laplace(shift, 12.0, n),  # heavy tails: a wide range, a loose W1 bound
            rng.uniform(-60 + shift, 40 + shift, n),
            rng.normal(10 + shift, 5.0, n),
            np.concatenate([rng.normal(-30, 4, n // 2), rng.normal(25, 6, n - n // 2)]) + shift,
            rng.normal(shift, 15.0, n),
            rng.uniform(0, 100, n),
        ]
    )


def _rank(sorted_col: np.ndarray, x: float) -> float:
    """The normalized rank of ``x`` among the data: mid-rank over ties."""
    lo = np.searchsorted(sorted_col, x, side="left")
    hi = np.searchsorted(sorted_col, x, side="right")
    return float((lo + hi) / 2 / sorted_col.size)


def test_merge_of_three_sites_is_exact_on_moments_and_bounded_on_quantiles() -> None:
    rng = np.random.default_rng(1)
    parts = [_site(rng, n, shift) for n, shift in ((3000, -40.0), (5000, 0.0), (7000, 55.0))]
    merged = fs.merge([{"action": fs.summarize(p, names=JOINTS)} for p in parts])["action"]
    every = np.concatenate(parts)
    assert merged.count == every.shape[0] == 15000
    assert merged.names == JOINTS
    np.testing.assert_allclose(merged.mean, every.mean(axis=0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(merged.std, every.std(axis=0), rtol=1e-9)
    np.testing.assert_array_equal(merged.min, every.min(axis=0))
    np.testing.assert_array_equal(merged.max, every.max(axis=0))

    assert merged.sketches is not None and all(s.is_estimation_mode() for s in merged.sketches)
    stats = fs.to_lerobot({"action": merged})["action"]
    cols = np.sort(every, axis=0)
    for q in fs.QUANTILES:
        est = stats[fs.quantile_key(q)]
        for d in range(6):
            assert abs(_rank(cols[:, d], float(est[d])) - q) <= EPS + 1 / every.shape[0], (q, d)


def test_to_lerobot_has_compute_stats_keys_shapes_and_values() -> None:
    cs = pytest.importorskip("lerobot.datasets.compute_stats")
    rng = np.random.default_rng(2)
    vec = _site(rng, 6000, 0.0).astype(np.float32)
    scalar = rng.normal(3.0, 2.0, 6000).astype(np.float32)  # a (N,) feature: stats of (1,)
    ours = fs.to_lerobot({"action": fs.summarize(vec), "reward": fs.summarize(scalar)})
    theirs = {
        "action": cs.get_feature_stats(vec, axis=0, keepdims=False),
        "reward": cs.get_feature_stats(scalar, axis=0, keepdims=True),
    }
    for key, data in (("action", vec), ("reward", scalar.reshape(-1, 1))):
        assert set(ours[key]) == set(theirs[key])
        for stat, value in theirs[key].items():
            assert ours[key][stat].shape == value.shape, (key, stat)
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(ours[key][stat], theirs[key][stat], rtol=1e-5, atol=1e-4)
        assert ours[key]["count"].tolist() == theirs[key]["count"].tolist() == [6000]
        cols = np.sort(data, axis=0)
        for q in fs.QUANTILES:
            k = fs.quantile_key(q)
            for d in range(data.shape[1]):
                mine = _rank(cols[:, d], float(ours[key][k].reshape(-1)[d]))
                lerobot = _rank(cols[:, d], float(theirs[key][k].reshape(-1)[d]))
                assert abs(mine - q) <= EPS, (key, k, d)
                # lerobot's own estimate is a 5000-bin histogram's: close to ours in rank.
                assert abs(mine - lerobot) <= EPS + 0.005, (key, k, d)


def test_a_camera_from_moments_pools_exactly_without_quantiles() -> None:
    shape = (3, 1, 1)
    a = fs.from_moments(
        100, np.full(shape, 0.4), np.full(shape, 0.1), np.zeros(shape), np.ones(shape),
        dtype="video", shape=(480, 640, 3),
    )  # fmt: skip
    b = fs.from_moments(
        300, np.full(shape, 0.6), np.full(shape, 0.2), np.zeros(shape), np.ones(shape),
        dtype="video", shape=(480, 640, 3),
    )  # fmt: skip
    out = fs.to_lerobot(fs.merge([{"cam": a}, {"cam": b}]))["cam"]
    assert sorted(out) == ["count", "max", "mean", "min", "std"]
    assert out["mean"].shape == shape and out["count"].tolist() == [400]
    # Pooled variance: within-site (100*0.01 + 300*0.04) / 400 plus between-site 0.0075.
    np.testing.assert_allclose(out["mean"], 0.55, rtol=1e-6)
    np.testing.assert_allclose(out["std"], np.sqrt(0.0325 + 0.0075), rtol=1e-6)


def test_merge_refuses_mismatching_shapes_and_drops_unshared_features() -> None:
    rng = np.random.default_rng(3)
    six, five = fs.summarize(rng.normal(size=(50, 6))), fs.summarize(rng.normal(size=(50, 5)))
    with pytest.raises(fs.FeatureStatsError, match=r"'action'.*part 0.*\[6\].*part 1.*\[5\]") as e:
        fs.merge([{"action": six}, {"action": five}])
    assert e.value.reason == "stats_mismatch"
    renamed = fs.summarize(rng.normal(size=(50, 6)), names=[*JOINTS[:-1], "jaw"])
    with pytest.raises(fs.FeatureStatsError, match="same joints"):
        fs.merge(
            [{"action": fs.summarize(rng.normal(size=(50, 6)), names=JOINTS)}, {"action": renamed}]
        )

    moments = fs.from_moments(50, six.mean, six.std, six.min, six.max, dtype="float32", shape=(6,))
    out = fs.merge([{"action": six, "only_here": six}, {"action": moments}])
    assert list(out) == ["action"] and out["action"].sketches is None
    assert "q50" not in fs.to_lerobot(out)["action"]


def _stats(rng: np.random.Generator) -> fs.SiteStats:
    shape = (3, 1, 1)
    return {
        "observation.state": fs.summarize(_site(rng, 4000, 5.0), names=JOINTS),
        "action": fs.summarize(_site(rng, 4000, 0.0), names=JOINTS),
        "observation.images.front": fs.from_moments(
            4000,
            np.full(shape, 0.5),
            np.full(shape, 0.2),
            np.zeros(shape),
            np.ones(shape),
            dtype="video",
            shape=(480, 640, 3),
            names=["height", "width", "channels"],  # info.json's, per axis
        ),
    }


def test_encode_decode_round_trip_is_deterministic() -> None:
    stats = _stats(np.random.default_rng(4))
    data = fs.encode(stats)
    assert data[:4] == MAGIC
    assert fs.encode(dict(reversed(list(stats.items())))) == data  # order-free
    back = fs.decode(data)
    assert fs.encode(back) == data
    assert set(back) == set(stats)
    for key, s in stats.items():
        b = back[key]
        assert (b.dtype, b.shape, b.names, b.count) == (s.dtype, s.shape, s.names, s.count)
        for name in ("mean", "m2", "min", "max"):
            np.testing.assert_array_equal(getattr(b, name), getattr(s, name))
    assert back["observation.images.front"].sketches is None
    assert (
        fs.to_lerobot(back)["action"]["q99"].tolist()
        == fs.to_lerobot(stats)["action"]["q99"].tolist()
    )
    assert len(data) < 100_000  # 12 sketched dims at k=200: about 55 KB


def _edit_header(data: bytes, edit) -> bytes:  # type: ignore[no-untyped-def]
    """The same body under a header changed by ``edit(doc)``."""
    magic, version, n = struct.unpack_from("<4sHI", data)
    doc = json.loads(data[10 : 10 + n])
    edit(doc)
    head = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return struct.pack("<4sHI", magic, version, len(head)) + head + data[10 + n :]


def _body_offset(data: bytes) -> int:
    return 10 + struct.unpack_from("<4sHI", data)[2]


def _refusals() -> dict[str, tuple[bytes, str]]:
    rng = np.random.default_rng(5)
    stats = {"action": fs.summarize(_site(rng, 3000, 0.0), names=JOINTS)}
    good = fs.encode(stats)
    body = _body_offset(good)  # action's mean: the body's first 6 float64
    nan = good[:body] + struct.pack("<d", float("nan")) + good[body + 8 :]
    m2_at = body + 6 * 8
    neg_var = good[:m2_at] + struct.pack("<d", -1.0) + good[m2_at + 8 :]
    sketch_at = body + 4 * 6 * 8
    garbage = good[:sketch_at] + b"\xff" * 16 + good[sketch_at + 16 :]
    # The last level offset past the items: datasketches deserializes it, and a query on
    # it reads out of bounds (SIGSEGV) -- the wire's own structure check refuses it.
    last_level = sketch_at + 20 + 4 * (good[sketch_at + 18] - 1)
    offset = good[:last_level] + struct.pack("<I", 5000) + good[last_level + 4 :]
    tiny = fs.from_moments(1, [0.0], [0.0], [0.0], [0.0], dtype="float32", shape=(1,))
    many = fs.encode({f"f{i:03d}": tiny for i in range(fs.MAX_FEATURES + 1)})

    def count_to(v: int):  # type: ignore[no-untyped-def]
        return lambda doc: doc["features"][0].update(count=v)

    return {
        "truncated body": (good[:-100], "truncated"),
        "truncated header": (good[:40], "truncated header"),
        "truncated prefix": (good[:6], "prefix"),
        "not ours": (b"PK\x03\x04" + good[4:], "magic"),
        "trailing bytes": (good + b"\0", "after the last feature"),
        "NaN": (nan, "NaN"),
        "negative variance": (neg_var, "std must be >= 0"),
        "negative count": (_edit_header(good, count_to(-3)), "count must be an int >= 1"),
        "count beside the sketches": (_edit_header(good, count_to(2999)), "sketch holds 3000"),
        "too many features": (many, f"at most {fs.MAX_FEATURES}"),
        "garbage sketch bytes": (garbage, "do not deserialize"),
        "KLL level offset out of bounds": (offset, "level offsets out of order"),
        "long name": (
            _edit_header(good, lambda d: d["features"][0].update(key="x" * 129)),
            "1 to 128",
        ),
        "names of no dim": (
            _edit_header(good, lambda d: d["features"][0].update(names=["a", "b"])),
            "one per dim",
        ),
        "rank 9": (
            _edit_header(good, lambda d: d["features"][0].update(shape=[1] * 9)),
            "at most 8",
        ),
    }


@pytest.mark.parametrize("case", sorted(_refusals()))
def test_decode_refuses_what_a_peer_must_not_send(case: str) -> None:
    data, message = _refusals()[case]
    with pytest.raises(fs.FeatureStatsError, match=message) as e:
        fs.decode(data)
    assert e.value.reason == "stats_invalid"


def test_decode_refuses_more_bytes_than_allowed() -> None:
    data = fs.encode(_stats(np.random.default_rng(6)))
    with pytest.raises(fs.FeatureStatsError, match=f"{len(data)} bytes, at most 1000") as e:
        fs.decode(data, max_bytes=1000)
    assert e.value.reason == "stats_too_large"


OFFSETS = np.array([3.0, -5.0, 0.0, 1.5, 100.0, 2.0])  # wrist_roll sits 100 degrees away


def test_w1_recovers_a_known_calibration_offset_within_its_bound() -> None:
    rng = np.random.default_rng(7)
    a_raw = _site(rng, 20_000, 0.0)
    a = fs.summarize(a_raw, names=JOINTS)
    b = fs.summarize(a_raw + OFFSETS, names=JOINTS)  # the same demonstrations, recalibrated
    w, bound = fs.wasserstein(a, b), fs.wasserstein_error_bound(a, b)
    assert np.all(np.abs(w - np.abs(OFFSETS)) <= bound), (w, bound)
    assert int(np.argmax(w)) == JOINTS.index("wrist_roll")
    # The bound is informative, not vacuous: a few degrees on a 100-degree shift.
    assert bound[4] < 0.1 * OFFSETS[4]
    np.testing.assert_array_equal(fs.wasserstein(b, a), w)


def test_w1_from_sketches_matches_scipy_on_the_raw_data() -> None:
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(8)
    a_raw = _site(rng, 20_000, 0.0)
    b_raw = _site(rng, 25_000, 0.0) * 1.3 + OFFSETS
    a, b = fs.summarize(a_raw), fs.summarize(b_raw)
    w, bound = fs.wasserstein(a, b), fs.wasserstein_error_bound(a, b)
    exact = np.array([stats.wasserstein_distance(a_raw[:, d], b_raw[:, d]) for d in range(6)])
    assert np.all(np.abs(w - exact) <= bound), (w, exact, bound)


def test_w1_below_k_values_is_exact_but_for_the_grid() -> None:
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(9)
    a_raw, b_raw = _site(rng, 150, 0.0), _site(rng, 120, 20.0)
    a, b = fs.summarize(a_raw), fs.summarize(b_raw)
    assert a.sketches is not None and not any(s.is_estimation_mode() for s in a.sketches)
    exact = np.array([stats.wasserstein_distance(a_raw[:, d], b_raw[:, d]) for d in range(6)])
    bound = fs.wasserstein_error_bound(a, b)
    assert np.all(np.abs(fs.wasserstein(a, b) - exact) <= bound)
    ranges = np.ptp(a_raw, axis=0) + np.ptp(b_raw, axis=0)
    assert np.all(bound < 0.05 * ranges)  # 2/n of a range per site, not KLL's 1.33 %


def test_w1_needs_sketches() -> None:
    m = fs.from_moments(10, [0.0], [1.0], [-1.0], [1.0], dtype="float32", shape=(1,))
    with pytest.raises(fs.FeatureStatsError) as e:
        fs.wasserstein(m, m)
    assert e.value.reason == "stats_unsketched"


def test_the_stated_bounds_at_k_200() -> None:
    assert fs.SKETCH_K == 200
    assert round(fs.quantile_rank_error(), 4) == 0.0133
