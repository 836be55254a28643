"""Strategy plugins, one file each, and the builder from the experiment's fl.strategy.

FedOpt and the robust aggregators run numba kernels (``kernels.py``); they are imported
when one is built, so a FedAvg server does not load them (it loads numba for the bulk
path's kernels only, common/bf16_kernels.py, where a scope is large enough to need them).
"""

from __future__ import annotations

from dvla.common.config import (
    FedAdagradConfig,
    FedAdamConfig,
    FedAvgConfig,
    FedAvgMConfig,
    FedProxConfig,
    FedYogiConfig,
    MedianConfig,
    StrategyConfig,
    TrimmedMeanConfig,
)
from dvla.server.strategies.fedavg import FedAvg, FedAvgM, FedProx
from dvla.server.strategy import Strategy


def build_strategy(cfg: StrategyConfig) -> Strategy:
    match cfg:
        case FedAvgConfig():
            return FedAvg(server_lr=cfg.server_lr)
        case FedProxConfig():
            return FedProx(mu=cfg.mu)
        case FedAvgMConfig():
            return FedAvgM(server_lr=cfg.server_lr, momentum=cfg.momentum)
        case FedAdamConfig() | FedYogiConfig() | FedAdagradConfig():
            from dvla.server.strategies.fedopt import FedOpt

            return FedOpt(cfg.name, lr=cfg.lr, beta1=cfg.beta1, beta2=cfg.beta2, tau=cfg.tau)
        case MedianConfig():
            from dvla.server.strategies.robust import Median

            return Median(server_lr=cfg.server_lr)
        case TrimmedMeanConfig():
            from dvla.server.strategies.robust import TrimmedMean

            return TrimmedMean(server_lr=cfg.server_lr, beta=cfg.beta)
    raise ValueError(
        f"unknown strategy {cfg!r}; valid: fedavg, fedavgm, fedprox, fedadam, "
        "fedyogi, fedadagrad, median, trimmed_mean"
    )
