"""The built-in strategies, one file each, and the builder from the experiment's fl.strategy.

Which strategy a name means is the plugin registry's (common/plugins.py): a strategy
plugin names its server part ``module:callable``, called here with its config. The
built-ins' callables are below (common/builtin_plugins.py names them). FedOpt and the
robust aggregators run numba kernels (``kernels.py``); they are imported when one is
built, so a FedAvg server does not load them (it loads numba for the bulk path's kernels
only, common/bf16_kernels.py, where a scope is large enough to need them).
"""

from __future__ import annotations

from typing import Any

from dvla.common.config import (
    FedAvgConfig,
    FedAvgMConfig,
    FedProxConfig,
    MedianConfig,
    PluginConfig,
    TrimmedMeanConfig,
)
from dvla.common.plugins import PluginError, resolve, strategy
from dvla.server.strategies.fedavg import FedAvg, FedAvgM, FedProx
from dvla.server.strategy import Strategy, StrategyContext


def build_strategy(cfg: PluginConfig, ctx: StrategyContext | None = None) -> Strategy:
    """The Strategy of the installed plugin that ``cfg.name`` names: its server part,
    called with the config and the context (default: a one-site experiment's)."""
    built = resolve(strategy(cfg.name).server)(cfg, ctx or StrategyContext())
    if not isinstance(built, Strategy):
        raise PluginError(
            f"strategy plugin {cfg.name!r} built a {type(built).__name__}, which is not a "
            "Strategy (server/strategy.py: name, state_names, configure_round, begin_round, "
            "apply, scalar_state, load_scalar_state)"
        )
    return built


def build_fedavg(cfg: FedAvgConfig, ctx: StrategyContext) -> Strategy:
    return FedAvg(server_lr=cfg.server_lr)


def build_fedprox(cfg: FedProxConfig, ctx: StrategyContext) -> Strategy:
    return FedProx(mu=cfg.mu)


def build_fedavgm(cfg: FedAvgMConfig, ctx: StrategyContext) -> Strategy:
    return FedAvgM(server_lr=cfg.server_lr, momentum=cfg.momentum)


def build_fedopt(cfg: Any, ctx: StrategyContext) -> Strategy:
    """FedAdam, FedYogi and FedAdagrad (their configs share the knobs; FedAdam's has
    bias_correction too)."""
    from dvla.server.strategies.fedopt import FedOpt

    return FedOpt(
        cfg.name,
        lr=cfg.lr,
        beta1=cfg.beta1,
        beta2=cfg.beta2,
        tau=cfg.tau,
        bias_correction=getattr(cfg, "bias_correction", False),
    )


def build_median(cfg: MedianConfig, ctx: StrategyContext) -> Strategy:
    from dvla.server.strategies.robust import Median

    return Median(server_lr=cfg.server_lr)


def build_trimmed_mean(cfg: TrimmedMeanConfig, ctx: StrategyContext) -> Strategy:
    from dvla.server.strategies.robust import TrimmedMean

    return TrimmedMean(server_lr=cfg.server_lr, beta=cfg.beta)
