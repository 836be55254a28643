"""data.site_sources and data.normalization: where each site's own data is, and the
refusals that say which keys are valid (issue 27)."""

from __future__ import annotations

import pytest

from dvla.common.config import ConfigError, parse_config


def _cfg(**data: object) -> dict:  # type: ignore[type-arg]
    return {
        "name": "so101",
        "backend": {"name": "lerobot", "policy": "pi05", "pretrained": "lerobot/pi05_base"},
        "data": {
            "features": {"action": [6]},
            "partitioning": {"scheme": "site_owned", "num_clients": 2},
            **data,
        },
        "fl": {"sites": ["lab-a", "lab-b"]},
    }


def test_each_site_trains_on_its_own_source_and_the_hash_is_kept_at_defaults() -> None:
    exp = parse_config(_cfg(site_sources={"lab-a": "a/so101", "lab-b": "/data/b"}))
    assert exp.data.source_of("lab-a") == "a/so101" and exp.data.source_of("lab-b") == "/data/b"
    assert exp.data.any_source == "a/so101" and exp.data.repo_id is None
    assert exp.data.normalization == "pooled"
    dumped = exp.model_dump(mode="json")["data"]
    assert "normalization" not in dumped  # the default: existing experiments keep their hash
    per_site = parse_config(
        _cfg(site_sources={"lab-a": "x"}, repo_id="r", normalization="per_site")
    )
    assert per_site.data.source_of("lab-b") == "r"  # a site left out: data.repo_id
    assert per_site.model_dump(mode="json")["data"]["normalization"] == "per_site"


@pytest.mark.parametrize(
    ("data", "fl", "message"),
    [
        ({"site_sources": {"lab-c": "x"}, "repo_id": "r"}, {}, "names lab-c, which fl.sites"),
        (
            {"site_sources": {"lab-a": "x"}, "partitioning": {"num_clients": 2}, "repo_id": "r"},
            {"sites": None},
            "only scheme site_owned uses",
        ),
        ({}, {}, "data.repo_id is required for the lerobot backend"),
        ({"normalization": "global"}, {}, "'pooled' or 'per_site'"),
        (
            {"site_sources": {"lab-a": "x"}},
            {"execution": "flower"},
            "under 'flower' every site trains on data.repo_id",
        ),
    ],
)
def test_refusals_say_what_is_valid(data: dict, fl: dict, message: str) -> None:  # type: ignore[type-arg]
    cfg = _cfg(**data)
    cfg["fl"].update(fl)
    if cfg["fl"].get("sites", ...) is None:
        del cfg["fl"]["sites"]
    with pytest.raises(ConfigError) as e:
        parse_config(cfg)
    assert message in str(e.value)
