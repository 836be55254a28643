"""A grpc site trains on its own share: the entry of the partition the server serves."""

from __future__ import annotations

from pathlib import Path

import pytest

from dvla.client.main import build_parser, site_data
from dvla.common.config import ConfigError, PartitionConfig
from dvla.common.partition import EpisodeInfo, partition


def _split(seed: int = 0):  # type: ignore[no-untyped-def]
    eps = [EpisodeInfo(e, (e % 8,), 10 + e) for e in range(40)]
    cfg = PartitionConfig(scheme="iid", num_clients=4, seed=seed, val_fraction=0.2)
    return partition(eps, 8, cfg)


def _args(*extra: str):  # type: ignore[no-untyped-def]
    base = ["--server", "h:1", "--site-id", "site-3", "--state-dir", "s", "--data", "DATA"]
    return build_parser().parse_args([*base, *extra])


def test_without_partition_file_the_site_takes_the_servers_entry() -> None:
    served = _split()
    d = site_data(_args(), served)
    entry = served.client("site-3")
    assert d.source == "DATA"
    assert d.episodes == list(entry.train_episodes) and d.val_episodes == list(entry.val_episodes)
    assert site_data(_args(), None).episodes is None  # no split served: the whole --data


def test_a_partition_file_must_agree_with_the_server(tmp_path: Path) -> None:
    same, other = tmp_path / "same.json", tmp_path / "other.json"
    same.write_text(_split().to_json())
    other.write_text(_split(seed=1).to_json())
    assert site_data(_args("--partition", str(same)), _split()).episodes == list(
        _split().client("site-3").train_episodes
    )
    with pytest.raises(ConfigError, match=r"another share .* than the server's"):
        site_data(_args("--partition", str(other)), _split())
    with pytest.raises(ConfigError, match="no client 'site-3'"):
        site_data(_args(), partition(
            [EpisodeInfo(0, (0,), 5), EpisodeInfo(1, (1,), 5)], 2, PartitionConfig(num_clients=2)
        ))  # fmt: skip
