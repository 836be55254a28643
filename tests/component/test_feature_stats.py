"""The sites' feature statistics on a real in-process server: kept as sent, pooled once
round 1 opens into the normalizer every plan carries, and refused when they do not decode
or do not match the experiment's features (issue 27)."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from dvla.common import featstats, normalizer
from dvla.common.shard import ShardDeclaration
from dvla.server.feature_stats import FeatureStatsStore
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import WireSite, base_config

JOINTS = ["shoulder_pan.pos", "wrist_roll.pos"]
SHARD = ShardDeclaration.of(range(3), 90, {"action": [2]})


def _cfg() -> dict:  # type: ignore[type-arg]
    cfg = base_config(rounds=1, sites=["site-a", "site-b"])
    cfg["data"] = {
        "features": {"action": [2]},
        "partitioning": {"scheme": "site_owned", "num_clients": 2},
    }
    return cfg


def _stats(offset: float, n: int, seed: int) -> featstats.SiteStats:
    rng = np.random.default_rng(seed)
    values = rng.normal(0.0, 5.0, (n, 2)) + np.array([0.0, offset])
    return {"action": featstats.summarize(values, names=JOINTS)}


def test_the_pool_is_the_merge_of_what_the_sites_sent_and_every_plan_carries_it(
    make_server,  # type: ignore[no-untyped-def]
) -> None:
    s = make_server(_cfg())
    sent = {"site-a": _stats(-50.0, 3000, 1), "site-b": _stats(50.0, 1000, 2)}
    raw = {k: featstats.encode(v) for k, v in sent.items()}
    sites = {k: WireSite(s, k) for k in sent}
    for sid, site in sites.items():
        site.register(shard=SHARD, feature_stats=raw[sid])
    # Kept as sent: the bytes `decent-vla heterogeneity` reads.
    stats_dir = s.fed.layout.stats
    assert {p.name: p.read_bytes() for p in (stats_dir / "sites").iterdir()} == {
        f"{k}.stats": v for k, v in raw.items()
    }
    seeder = next(w for w in sites.values() if w.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL)
    assert seeder.upload_initial().committed
    plans = [w.wait() for w in sites.values()]
    assert all(p.action == pb.ROUND_ACTION_TRAIN for p in plans)
    # One pool, the same in every plan and on disk (KLL merges draw random bits, so the
    # pool is made once and kept, never recomputed).
    want = (stats_dir / "pooled.json").read_bytes()
    assert [p.plan.normalizer for p in plans] == [want, want]
    pooled = normalizer.decode(want)["action"]
    # 3000 frames around -50 and 1000 around +50 on wrist_roll: the moments are exact,
    # the quantiles within the sketches' rank error.
    a = np.random.default_rng(1).normal(0, 5, (3000, 2)) + np.array([0.0, -50.0])
    every = np.concatenate(
        [a, np.random.default_rng(2).normal(0, 5, (1000, 2)) + np.array([0.0, 50.0])]
    )
    np.testing.assert_allclose(pooled["mean"], every.mean(0), rtol=1e-6)
    np.testing.assert_allclose(pooled["std"], every.std(0), rtol=1e-6)
    np.testing.assert_array_equal(pooled["min"], every.min(0).astype(np.float32))
    np.testing.assert_array_equal(pooled["max"], every.max(0).astype(np.float32))
    assert pooled["count"].tolist() == [4000]
    eps = featstats.quantile_rank_error()
    for key, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        ranks = (every <= pooled[key].astype(np.float64)).mean(axis=0)
        assert np.all(np.abs(ranks - q) <= eps + 1 / len(every)), (key, ranks)


def test_statistics_that_do_not_decode_or_do_not_fit_are_refused(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server(_cfg())
    site = WireSite(s, "site-a")
    with pytest.raises(grpc.RpcError) as e:
        site.register(shard=SHARD, feature_stats=b"DVFS\x01\x00garbage")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "the site's feature statistics" in e.value.details()
    assert s.rejected("bad_stats") == 1
    three = {"action": featstats.summarize(np.zeros((10, 3)))}
    with pytest.raises(grpc.RpcError) as e:
        site.register(shard=SHARD, feature_stats=featstats.encode(three))
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "statistics of action have shape [3], data.features says [2]" in e.value.details()
    assert s.rejected("stats_mismatch") == 1
    assert not (s.fed.layout.stats / "sites").exists()  # nothing kept of a refused site


def test_the_pool_is_made_once_and_read_back_after_a_restart(tmp_path) -> None:  # type: ignore[no-untyped-def]
    store = FeatureStatsStore(tmp_path / "stats")
    for sid, off in (("site-a", 0.0), ("site-b", 10.0)):
        store.put(sid, featstats.encode(_stats(off, 50, 0)))
    first = store.pool(store.site_ids())
    store.put("site-c", featstats.encode(_stats(99.0, 50, 0)))  # joins later
    assert store.pool(store.site_ids()) == first
    again = FeatureStatsStore(tmp_path / "stats")  # a restarted server
    assert again.pooled == first and again.pool(again.site_ids()) == first
    assert again.site_ids() == ["site-a", "site-b", "site-c"]
