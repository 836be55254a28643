"""A site's declared training shard against the experiment: the benchmark partition's
entry (episode digest, episodes, frames) or, with scheme site_owned, data.features."""

from __future__ import annotations

import pytest

from dvla.common.config import ConfigError, parse_config
from dvla.common.partition import EpisodeInfo, partition
from dvla.common.shard import (
    ShardDeclaration,
    ShardMismatch,
    check_partition_matches,
    check_shard,
    episodes_sha256,
    expected_of,
)
from dvla.common.wire import shard_from_pb, shard_to_pb
from dvla.v1 import federation_pb2 as pb

FEATURES = {"observation.state": [8], "action": [7], "observation.images.image": [64, 64, 3]}


def _exp(scheme: str = "task_round_robin", **data: object):  # type: ignore[no-untyped-def]
    return parse_config(
        {
            "name": "shard",
            "backend": {"name": "numpy"},
            "data": {
                "repo_id": "some/dataset",
                "partitioning": {"scheme": scheme, "num_clients": 2, "val_fraction": 0.25},
                **data,
            },
        }
    )


def _manifest(exp):  # type: ignore[no-untyped-def]
    # 4 tasks x 3 episodes, episode e has 10 + e frames: unequal shards.
    eps = [EpisodeInfo(e, (e // 3,), 10 + e) for e in range(12)]
    return partition(eps, 4, exp.data.partitioning)


def test_the_partition_entry_is_accepted_and_anything_else_refused() -> None:
    exp = _exp()
    m = _manifest(exp)
    entry = m.client("site-1")
    ok = ShardDeclaration.of(entry.train_episodes, entry.num_train_frames, {"action": [7]})
    check_shard(exp, m, "site-1", ok)
    assert ok == ShardDeclaration.of(entry.train_episodes, entry.num_train_frames, ok.features)
    assert expected_of(entry).episodes_sha256 == episodes_sha256(reversed(entry.train_episodes))

    whole = ShardDeclaration.of(range(12), sum(10 + e for e in range(12)))
    with pytest.raises(ShardMismatch) as e:
        check_shard(exp, m, "site-1", whole)  # a site that would train on every episode
    msg = str(e.value)
    assert e.value.reason == "shard_mismatch"
    assert f"episodes 12 (the partition's: {len(entry.train_episodes)})" in msg
    assert "frames" in msg and "episode digest" in msg and m.sha256[:16] in msg

    other = ShardDeclaration.of(m.client("site-0").train_episodes, entry.num_train_frames)
    with pytest.raises(ShardMismatch, match="episode digest"):
        check_shard(exp, m, "site-1", other)  # another site's share, same frame count
    with pytest.raises(ShardMismatch, match="declares no training shard"):
        check_shard(exp, m, "site-1", None)
    with pytest.raises(ShardMismatch, match=r"no client 'site-7'.*site-0, site-1"):
        check_shard(exp, m, "site-7", ok)


def test_without_a_split_nothing_is_checked() -> None:
    check_shard(_exp(), None, "site-0", None)  # the numpy backend: no dataset


def test_site_owned_checks_the_experiments_features() -> None:
    exp = _exp("site_owned", features=FEATURES)
    assert exp.data.features == FEATURES
    good = ShardDeclaration.of(
        range(5), 321, {**FEATURES, "observation.images.image2": [64, 64, 3]}
    )
    check_shard(exp, None, "lab-a", good)  # extra features are the site's business
    bad = ShardDeclaration.of(range(5), 321, {"observation.state": [6], "action": [7]})
    with pytest.raises(ShardMismatch) as e:
        check_shard(exp, None, "lab-b", bad)
    msg = str(e.value)
    assert e.value.reason == "feature_mismatch"
    assert "missing observation.images.image" in msg
    assert "observation.state shape [6] (expected [8])" in msg
    assert "the site's features: action, observation.state" in msg
    with pytest.raises(ShardMismatch, match="site_owned needs each site to declare"):
        check_shard(exp, None, "lab-c", None)


def test_site_owned_needs_the_features_in_the_experiment() -> None:
    with pytest.raises(ConfigError, match=r"data: .*data.features .* is required for .*site_owned"):
        _exp("site_owned")
    with pytest.raises(ValueError, match="site_owned splits nothing"):
        _manifest(_exp("site_owned", features=FEATURES))


def test_a_manifest_of_another_split_is_refused() -> None:
    m = _manifest(_exp())
    check_partition_matches(m, _exp())
    other = parse_config({**_exp().model_dump(mode="json"), "data": {
        "repo_id": "some/dataset",
        "partitioning": {"scheme": "iid", "num_clients": 2, "seed": 3, "val_fraction": 0.25},
    }})  # fmt: skip
    with pytest.raises(ValueError) as e:
        check_partition_matches(m, other)
    assert "scheme 'task_round_robin' (the experiment says 'iid')" in str(e.value)
    assert "seed 0 (the experiment says 3)" in str(e.value)


def test_the_declaration_crosses_the_wire_and_is_bounded() -> None:
    d = ShardDeclaration.of([3, 1, 2], 99, FEATURES)
    assert shard_from_pb(pb.ShardSpec.FromString(shard_to_pb(d).SerializeToString())) == d
    spec = shard_to_pb(d)
    spec.features.add(name="x" * 200, shape=[1])
    with pytest.raises(ValueError, match="feature name"):
        shard_from_pb(spec)
    spec = shard_to_pb(d)
    spec.features.add(name="deep", shape=[1] * 9)
    with pytest.raises(ValueError, match="at most 8"):
        shard_from_pb(spec)
    spec = shard_to_pb(d)
    spec.episodes_sha256 = "abc"
    with pytest.raises(ValueError, match="64-character"):
        shard_from_pb(spec)


def test_the_server_loads_and_checks_the_manifest_of_a_split(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from argparse import Namespace

    from dvla.server.main import _partition

    exp = _exp()
    with pytest.raises(ConfigError, match="needs the partition manifest: pass --partition"):
        _partition(exp, Namespace(partition=None))  # sites would train on everything
    path = tmp_path / "partition.json"
    path.write_text(_manifest(exp).to_json())
    assert _partition(exp, Namespace(partition=str(path))).to_json() == path.read_text()
    other = _exp("iid")
    with pytest.raises(ConfigError, match="is not the split of experiment"):
        _partition(other, Namespace(partition=str(path)))
    owned = _exp("site_owned", features=FEATURES)
    assert _partition(owned, Namespace(partition=None)) is None
    with pytest.raises(ConfigError, match="site_owned has no split"):
        _partition(owned, Namespace(partition=str(path)))
