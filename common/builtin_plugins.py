"""decent-vla's own strategies, policies, codec and runtimes, registered as plugins.

pyproject.toml names each object below in its entry-point group, exactly as a third-party
distribution names its own (docs/plugins.md): the schema, the builders and
`decent-vla plugins` find them the same way. The config models are the schema's
(common/config.py); what builds each heavy part is named, not imported, so a site never
imports a strategy's server half and the server never imports a policy.
"""

from __future__ import annotations

from dvla.common.config import (
    FedAdagradConfig,
    FedAdamConfig,
    FedAvgConfig,
    FedAvgMConfig,
    FedProxConfig,
    FedYogiConfig,
    LerobotBackendConfig,
    MedianConfig,
    NumpyBackendConfig,
    TrimmedMeanConfig,
)
from dvla.common.plugins import CodecPlugin, PolicyPlugin, RuntimePlugin, StrategyPlugin

_BUILD = "dvla.server.strategies"


def _server_lr_label(cfg: FedAvgConfig | FedAvgMConfig | MedianConfig | TrimmedMeanConfig) -> str:
    return cfg.name if cfg.server_lr == 1.0 else f"{cfg.name} lr={cfg.server_lr:g}"


def _fedopt_label(cfg: FedAdamConfig | FedYogiConfig | FedAdagradConfig) -> str:
    return f"{cfg.name} lr={cfg.lr:g}"


def _fedprox_label(cfg: FedProxConfig) -> str:
    return f"fedprox mu={cfg.mu:g}"


# ------------------------------------------------------------------------- strategies
FEDAVG = StrategyPlugin(FedAvgConfig, server=f"{_BUILD}:build_fedavg", label=_server_lr_label)
FEDAVGM = StrategyPlugin(FedAvgMConfig, server=f"{_BUILD}:build_fedavgm", label=_server_lr_label)
# FedProx (Li et al. 2020, eq. 2): the site adds mu/2 ||theta - theta_global||^2 to its
# local loss; only sent to a site whose backend supports_proximal.
FEDPROX = StrategyPlugin(
    FedProxConfig,
    server=f"{_BUILD}:build_fedprox",
    site_keys={"proximal_mu": float},
    label=_fedprox_label,
)
FEDADAM = StrategyPlugin(FedAdamConfig, server=f"{_BUILD}:build_fedopt", label=_fedopt_label)
FEDYOGI = StrategyPlugin(FedYogiConfig, server=f"{_BUILD}:build_fedopt", label=_fedopt_label)
FEDADAGRAD = StrategyPlugin(FedAdagradConfig, server=f"{_BUILD}:build_fedopt", label=_fedopt_label)
MEDIAN = StrategyPlugin(MedianConfig, server=f"{_BUILD}:build_median", label=_server_lr_label)
TRIMMED_MEAN = StrategyPlugin(
    TrimmedMeanConfig, server=f"{_BUILD}:build_trimmed_mean", label=_server_lr_label
)

# ------------------------------------------------------------------------- policies
LEROBOT = PolicyPlugin(
    LerobotBackendConfig, build="dvla.client.backends.lerobot_backend:build_lerobot_backend"
)
NUMPY = PolicyPlugin(NumpyBackendConfig, build="dvla.client.backends.numpy_backend:build")

# ------------------------------------------------------------------------- codecs
# Today's delta codec: the float32 delta rounded to bfloat16 (round to nearest even),
# then byte-shuffled and zstd-compressed by transfer.compression.
BF16 = CodecPlugin("bf16", wire_dtype="bfloat16", lossless=True, title="bfloat16, lossless")

# ------------------------------------------------------------------------- runtimes
LOCAL = RuntimePlugin("local", "decent-vla, sites on this machine")
GRPC = RuntimePlugin("grpc", "decent-vla, remote sites", sites_local=False)
FLOWER = RuntimePlugin(
    "flower",
    "Flower",
    module="flwr",
    modes=("simulation", "deployment"),
    launch="dvla.runtimes.flower.launch",
    extra="flower",
)
NVFLARE = RuntimePlugin(
    "nvflare",
    "NVIDIA FLARE",
    module="nvflare",
    modes=("simulation", "deployment"),
    launch="dvla.runtimes.nvflare.launch",
    extra="nvflare",
)
