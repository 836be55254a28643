"""The plugin registry (common/plugins.py): what entry points bring, and what is refused.

Entry points are faked at the one seam the registry reads (``entry_points``); the schema
is assembled from a registry holding a strategy no distribution ships, and the built-ins
are read from this environment's real install.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pytest
from pydantic import Field

from dvla.common import plugins
from dvla.common.config import (
    ConfigError,
    PluginConfig,
    experiment_model,
    export_json_schema,
    parse_config,
)
from dvla.common.delta_codecs import AbsmaxCodec
from dvla.common.plugins import PluginError, Registry, StrategyPlugin, discover
from dvla.common.round_config import check_round_config, site_config_keys
from dvla.server.sites import FederationError, check_plugins

ROOT = Path(__file__).resolve().parents[2]


class CoinConfig(PluginConfig):
    name: Literal["coin"] = "coin"
    bias: float = Field(0.5, ge=0, le=1)


COIN = StrategyPlugin(CoinConfig, server="tests.unit.test_plugins:_build", site_keys={"flip": int})


@dataclass
class _Dist:
    name: str
    version: str


@dataclass
class _EP:
    name: str
    obj: Any
    group: str = "dvla.strategies"
    dist: _Dist | None = None
    value: str = "tests:fake"

    def load(self) -> Any:
        if isinstance(self.obj, Exception):
            raise self.obj
        return self.obj


def _fake(monkeypatch: pytest.MonkeyPatch, eps: list[_EP]) -> None:
    def entry_points(group: str) -> list[_EP]:
        return [ep for ep in eps if ep.group == group]

    monkeypatch.setattr(plugins, "entry_points", entry_points)


def _with_coin() -> Registry:
    real = plugins.registry()
    coin = plugins.Plugin("strategy", "coin", COIN, "dvla-coin", "1.2.3", "dvla_coin:PLUGIN")
    kinds = list(plugins.GROUPS)
    return Registry(
        tuple(sorted((*real.plugins, coin), key=lambda p: (kinds.index(p.kind), p.name)))
    )


def _exp(strategy: dict[str, Any]) -> dict[str, Any]:
    return {"name": "t", "backend": {"name": "numpy"}, "fl": {"strategy": strategy}}


def test_the_built_ins_register_through_entry_points_like_any_plugin() -> None:
    reg = discover()
    assert set(reg.names("strategy")) >= {"fedavg", "fedprox", "fedadam", "median"}
    assert set(reg.names("policy")) >= {"lerobot", "numpy"}
    assert "bf16" in reg.names("codec")
    assert set(reg.names("runtime")) >= {"local", "grpc", "flower", "nvflare"}
    own = {(p.kind, p.name): p.entry_point for p in reg if p.distribution == "decent-vla"}
    # Exactly pyproject.toml's entry-point tables: nothing is registered another way.
    tables = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    kinds = {group: kind for kind, group in plugins.GROUPS.items()}
    declared = {(kinds[g], n): v for g, eps in tables.items() for n, v in eps.items()}
    assert own == declared
    assert all(v.startswith("dvla.common.builtin_plugins:") for v in own.values())
    for kind in plugins.GROUPS:
        assert list(reg.names(kind)) == sorted(reg.names(kind))


def test_a_name_two_distributions_register_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake(
        monkeypatch,
        [
            _EP("coin", COIN, dist=_Dist("dvla-coin", "1.0")),
            _EP("coin", COIN, dist=_Dist("other-coin", "2.0"), value="other:PLUGIN"),
        ],
    )
    with pytest.raises(PluginError, match=r"two distributions register the strategy 'coin'"):
        discover()


def test_one_distribution_seen_twice_is_one_plugin(monkeypatch: pytest.MonkeyPatch) -> None:
    dist = _Dist("dvla-coin", "1.0")
    _fake(monkeypatch, [_EP("coin", COIN, dist=dist), _EP("coin", COIN, dist=dist)])
    assert discover().names("strategy") == ("coin",)


@pytest.mark.parametrize(
    ("ep", "message"),
    [
        (_EP("coin", object()), r"'coin' .* is a object; a strategy is a StrategyPlugin"),
        (_EP("penny", COIN), r"names its plugin 'coin'; the two must agree"),
        (
            _EP("coin", ImportError("no module named torch")),
            r"'coin' of group 'dvla.strategies' .*does not load: ImportError: no module",
        ),
    ],
)
def test_a_broken_plugin_is_named_in_the_error(
    monkeypatch: pytest.MonkeyPatch, ep: _EP, message: str
) -> None:
    ep.dist = _Dist("dvla-coin", "1.0")
    _fake(monkeypatch, [ep])
    with pytest.raises(PluginError, match=message):
        discover()


def test_an_unknown_name_lists_the_installed_ones() -> None:
    with pytest.raises(PluginError, match=r"no strategy named 'krum2' .*installed: .*fedavg"):
        plugins.registry().get("strategy", "krum2")


def test_a_plugin_strategy_is_part_of_the_schema(monkeypatch: pytest.MonkeyPatch) -> None:
    reg = _with_coin()
    monkeypatch.setattr(plugins, "registry", lambda: reg)
    exp = parse_config(_exp({"name": "coin", "bias": 0.25}))
    assert isinstance(exp.fl.strategy, CoinConfig)
    assert exp.fl.strategy.bias == 0.25
    # It dumps with its own fields, and the dump validates back to the same experiment.
    assert exp.model_dump(mode="json")["fl"]["strategy"] == {"name": "coin", "bias": 0.25}
    assert experiment_model(reg).model_validate(exp.model_dump(mode="json")) == exp
    schema = export_json_schema()
    assert "CoinConfig" in schema["$defs"]
    assert "CoinConfig" not in export_json_schema({"decent-vla"})["$defs"]


def test_a_plugin_strategy_is_validated_strictly(monkeypatch: pytest.MonkeyPatch) -> None:
    reg = _with_coin()
    monkeypatch.setattr(plugins, "registry", lambda: reg)
    with pytest.raises(ConfigError) as info:
        parse_config(_exp({"name": "coin", "bias": 2, "edge": True}))
    message = str(info.value)
    assert "fl.strategy.bias: Input should be less than or equal to 1 (got 2)" in message
    assert (
        "fl.strategy.edge: unknown key (not part of the schema); valid keys here: name, bias"
        in (message)
    )
    with pytest.raises(ConfigError, match=r"unknown name 'coins'; valid names: coin, fedadagrad"):
        parse_config(_exp({"name": "coins"}))


def test_without_the_plugin_its_name_is_refused_with_the_installed_ones() -> None:
    with pytest.raises(ConfigError, match=r"fl.strategy: unknown name 'coin'; valid names: fed"):
        parse_config(_exp({"name": "coin"}))


def test_round_keys_are_the_ones_the_strategy_declares(monkeypatch: pytest.MonkeyPatch) -> None:
    reg = _with_coin()
    monkeypatch.setattr(plugins, "registry", lambda: reg)
    assert site_config_keys("coin") == {"flip": int}
    assert site_config_keys("fedprox") == {"proximal_mu": float}
    assert check_round_config({"flip": 3}, "coin") == {"flip": 3}
    with pytest.raises(ValueError, match=r"'proximal_mu' is unknown to strategy 'coin'"):
        check_round_config({"proximal_mu": 0.1}, "coin")
    with pytest.raises(ValueError, match="want a int"):
        check_round_config({"flip": "heads"}, "coin")


SERVER = [
    {"kind": "strategy", "name": "coin", "distribution": "dvla-coin", "version": "1.2.3"},
    {"kind": "policy", "name": "numpy", "distribution": "decent-vla", "version": "0.1.0"},
]


def test_a_site_with_another_plugin_version_is_refused() -> None:
    other = [dict(SERVER[0], version="1.2.4"), SERVER[1]]
    with pytest.raises(FederationError) as info:
        check_plugins(SERVER, other, "site-a")
    err = info.value
    assert (err.code, err.reason) == ("FAILED_PRECONDITION", "plugin_version")
    assert "strategy 'coin' is dvla-coin 1.2.4; the server runs dvla-coin 1.2.3" in str(err)
    check_plugins(SERVER, SERVER, "site-a")  # the same: accepted


def test_a_site_that_declares_nothing_is_refused_only_for_a_third_party_plugin() -> None:
    check_plugins(SERVER[1:], [], "site-a")  # a site of the previous version: built-ins only
    with pytest.raises(FederationError, match=r"'coin' is nothing installed"):
        check_plugins(SERVER, [], "site-a")
    with pytest.raises(FederationError, match=r"policy 'numpy' is nothing installed"):
        check_plugins(SERVER, SERVER[:1], "site-a")  # declares some: must declare all


class SignConfig(PluginConfig):
    """A third-party codec's section: signSGD-like, one scale per block of 64."""

    name: Literal["sign"] = "sign"
    error_feedback: bool = True


def build_sign(cfg: SignConfig) -> AbsmaxCodec:
    return AbsmaxCodec("sign", 64, cfg.error_feedback, bits=4)


def test_a_codec_plugin_is_spelled_in_yaml_and_builds_its_codec(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = plugins.registry()
    sign = plugins.CodecPlugin(
        SignConfig, wire_dtype="uint8", lossless=False, build=f"{__name__}:build_sign"
    )
    reg = Registry((*real.plugins, plugins.Plugin("codec", "sign", sign, "q", "1", "q:S")))
    monkeypatch.setattr(plugins, "registry", lambda: reg)
    exp = {"name": "t", "backend": {"name": "numpy"}, "transfer": {"delta_codec": "sign"}}
    cfg = parse_config(exp)
    assert cfg.transfer.delta_codec == SignConfig()
    codec = cfg.transfer.codec("delta")
    assert (codec.name, codec.block, codec.error_feedback) == ("sign", 64, True)
    assert cfg.transfer.codec("broadcast") is None  # the broadcast stays bf16
    with pytest.raises(ConfigError, match=r"valid names: bf16, int4, int8, nf4, topk, sign"):
        parse_config(exp | {"transfer": {"delta_codec": "zip"}})
    assert parse_config(exp | {"transfer": {}}).transfer.delta_codec.name == "bf16"


def test_a_distribution_on_the_path_is_found_without_touching_this_repository(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The real mechanism: a dist-info with an entry point, as pip installs one."""
    (tmp_path / "dvla_coin.py").write_text("from tests.unit.test_plugins import COIN as PLUGIN\n")
    info = tmp_path / "dvla_coin-2.5.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dvla-coin\nVersion: 2.5.0\n")
    (info / "entry_points.txt").write_text("[dvla.strategies]\ncoin = dvla_coin:PLUGIN\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    coin = discover().get("strategy", "coin")
    assert (coin.distribution, coin.version, coin.spec) == ("dvla-coin", "2.5.0", COIN)
