"""The experiment's partition on a real in-process server: served with the experiment,
held to at registration, and FedAvg weighted by each site's shard (paper Sec. III, n_k)."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from dvla.common.partition import EpisodeInfo, PartitionManifest, partition
from dvla.common.shard import ShardDeclaration, expected_of
from dvla.common.tensors import f32_to_bf16_bits
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import WireSite, base_config, initial, manifest


def _cfg(weighting: str = "frames", **partitioning: object) -> dict:  # type: ignore[type-arg]
    cfg = base_config(rounds=1)
    cfg["data"] = {
        "repo_id": "some/dataset",
        "weighting": weighting,
        "partitioning": {"num_clients": 2, "val_fraction": 0.25, **partitioning},
    }
    return cfg


def _split(cfg: dict) -> PartitionManifest:  # type: ignore[type-arg]
    from dvla.common.config import parse_config

    # 4 tasks: site-0 gets tasks 0, 2 (2 episodes each), site-1 tasks 1, 3 (5 each), and
    # episodes of unequal lengths: shards differ in episodes and in frames.
    sizes = [2, 5, 2, 5]
    eps, idx = [], 0
    for task, n in enumerate(sizes):
        for _ in range(n):
            eps.append(EpisodeInfo(idx, (task,), 20 + 3 * idx))
            idx += 1
    return partition(eps, len(sizes), parse_config(cfg).data.partitioning)


def _code(fn) -> tuple[grpc.StatusCode, str]:  # type: ignore[no-untyped-def]
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value.code(), e.value.details()


def test_the_server_serves_the_partition_and_refuses_another_shard(make_server) -> None:  # type: ignore[no-untyped-def]
    cfg = _cfg()
    split = _split(cfg)
    s = make_server(cfg, partition=split)
    resp = s.stub.GetExperiment(pb.GetExperimentRequest(site_id="site-1"), timeout=10)
    served = PartitionManifest.from_json(resp.partition_json)  # hash-checked on parse
    assert served.to_json() == split.to_json()

    own = expected_of(split.client("site-1"))
    assert WireSite(s, "site-1").register(shard=own).session_token
    # Every episode of the dataset: a site that did not restrict itself to its share.
    whole = ShardDeclaration.of(range(14), sum(20 + 3 * i for i in range(14)))
    code, msg = _code(lambda: WireSite(s, "site-0").register(shard=whole))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert "training shard differs from its partition entry" in msg and "episodes 14" in msg
    code, msg = _code(lambda: WireSite(s, "site-0").register())
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "declares no training shard" in msg
    code, msg = _code(lambda: WireSite(s, "site-9").register(shard=own))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "no client 'site-9'" in msg
    assert s.rejected("shard_mismatch") == 3
    assert "site-0" not in s.fed.sites.sites  # a refused site is not registered


def test_site_owned_checks_features_and_serves_no_partition(make_server) -> None:  # type: ignore[no-untyped-def]
    cfg = _cfg(scheme="site_owned")
    cfg["data"]["features"] = {"observation.state": [8], "action": [7]}
    s = make_server(cfg)
    resp = s.stub.GetExperiment(pb.GetExperimentRequest(site_id="lab-a"), timeout=10)
    assert resp.partition_json == ""
    ok = ShardDeclaration.of(range(3), 90, {"observation.state": [8], "action": [7]})
    assert WireSite(s, "lab-a").register(shard=ok).session_token
    bad = ShardDeclaration.of(range(3), 90, {"observation.state": [6], "action": [7]})
    code, msg = _code(lambda: WireSite(s, "lab-b").register(shard=bad))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert "observation.state shape [6] (expected [8])" in msg
    assert s.rejected("feature_mismatch") == 1


@pytest.mark.parametrize("weighting", ["frames", "episodes"])
def test_fedavg_weights_each_site_by_its_shard(make_server, weighting: str) -> None:  # type: ignore[no-untyped-def]
    cfg = _cfg(weighting)
    split = _split(cfg)
    s = make_server(cfg, partition=split)
    sites = {sid: WireSite(s, sid) for sid in ("site-0", "site-1")}
    shards = {sid: expected_of(split.client(sid)) for sid in sites}
    for sid, site in sites.items():
        site.register(shard=shards[sid])
    seeder = next(w for w in sites.values() if w.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL)
    assert seeder.upload_initial().committed
    rng = np.random.default_rng(0)
    deltas = {sid: rng.standard_normal(manifest().numel).astype(np.float32) for sid in sites}
    for sid, site in sites.items():
        assert site.wait().action == pb.ROUND_ACTION_TRAIN
        sh = shards[sid]
        bits = f32_to_bf16_bits(deltas[sid]).tobytes()
        # site-1 claims another count in its upload: the shard it registered (checked
        # against the partition) is its weight.
        claim = (sh.num_frames, sh.num_episodes) if sid == "site-0" else (1, 1)
        msgs = site.messages(
            bits,
            round=1,
            kind=pb.PAYLOAD_KIND_DELTA,
            itemsize=2,
            samples=claim[0],
            episodes=claim[1],
        )
        assert site.upload(msgs).committed
    assert sites["site-0"].wait(after=1).action == pb.ROUND_ACTION_DONE

    n = {
        sid: float(sh.num_frames if weighting == "frames" else sh.num_episodes)
        for sid, sh in shards.items()
    }
    assert n["site-0"] != n["site-1"]  # the point: unequal shards
    total = sum(n.values())
    want = initial().astype(np.float64)
    for sid in sorted(sites):  # numpy reference: bf16 deltas, fp64 weighted mean
        d = (f32_to_bf16_bits(deltas[sid]).astype(np.uint32) << 16).view(np.float32)
        want += n[sid] / total * d.astype(np.float64)
    np.testing.assert_allclose(s.fed.master, want.astype(np.float32), rtol=0, atol=2e-6)

    row = json.loads((s.fed.state_dir / "rounds.jsonl").read_text().splitlines()[-1])
    assert row["weighting"] == weighting
    assert {sid: v["weight"] for sid, v in row["sites"].items()} == n
    assert row["sites"]["site-0"]["num_episodes"] == shards["site-0"].num_episodes
