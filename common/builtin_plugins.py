"""decent-vla's own strategies, policies, codec and runtimes, registered as plugins.

pyproject.toml names each object below in its entry-point group, exactly as a third-party
distribution names its own (docs/plugins.md): the schema, the builders and
`decent-vla plugins` find them the same way. The config models are the schema's
(common/config.py); what builds each heavy part is named, not imported, so a site never
imports a strategy's server half and the server never imports a policy.
"""

from __future__ import annotations

from dvla.common.config import (
    Bf16CodecConfig,
    FedAdagradConfig,
    FedAdamConfig,
    FedAvgConfig,
    FedAvgMConfig,
    FedProxConfig,
    FedYogiConfig,
    Int4CodecConfig,
    Int8CodecConfig,
    LerobotBackendConfig,
    MedianConfig,
    Nf4CodecConfig,
    NumpyBackendConfig,
    TopKCodecConfig,
    TrimmedMeanConfig,
)
from dvla.common.plugins import (
    CodecPlugin,
    LerobotPolicyPlugin,
    PolicyPlugin,
    RuntimePlugin,
    StrategyPlugin,
)

_BUILD = "dvla.server.strategies"


def _server_lr_label(cfg: FedAvgConfig | FedAvgMConfig | MedianConfig | TrimmedMeanConfig) -> str:
    return cfg.name if cfg.server_lr == 1.0 else f"{cfg.name} lr={cfg.server_lr:g}"


def _fedopt_label(cfg: FedAdamConfig | FedYogiConfig | FedAdagradConfig) -> str:
    # Adam's bias correction (Flower's convention) is named: its steps differ from ours.
    bc = " bias-corrected" if getattr(cfg, "bias_correction", False) else ""
    return f"{cfg.name} lr={cfg.lr:g}{bc}"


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
MEDIAN = StrategyPlugin(
    MedianConfig, server=f"{_BUILD}:build_median", label=_server_lr_label, single_updates=True
)
TRIMMED_MEAN = StrategyPlugin(
    TrimmedMeanConfig,
    server=f"{_BUILD}:build_trimmed_mean",
    label=_server_lr_label,
    single_updates=True,
)

# ------------------------------------------------------------------------- policies
LEROBOT = PolicyPlugin(
    LerobotBackendConfig, build="dvla.client.backends.lerobot_backend:build_lerobot_backend"
)
NUMPY = PolicyPlugin(NumpyBackendConfig, build="dvla.client.backends.numpy_backend:build")

# ------------------------------------------------------------------------- lerobot policies
# Module prefixes are the real module names of lerobot 0.6.1 (FACTS.md, "Module prefixes").
# The paper's LoRA: "attention and MLP projections", r=64. Its Table II counts are
# reproduced by (a) for pi0.5, openpi's Gemma LoRA names (q/k/v/o, gate/up/down; they also
# match SigLIP's q/k/v): 118 M = 0.12 B; (b) for SmolVLA, every attention and MLP
# projection, SigLIP's out_proj and fc1/fc2 included: 41.6 M = 0.04 B (without them
# 34.6 M = 0.03 B).
_GEMMA_LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
_LM_LORA_TARGETS = (*_GEMMA_LORA_TARGETS, "out_proj", "fc1", "fc2")


def _vla_overrides(scope: str, outside_scope: str) -> dict[str, bool]:
    # SmolVLA and pi0.5 train the whole model, as the paper does.
    return {"train_expert_only": False, "freeze_vision_encoder": False}


def _groot_overrides(scope: str, outside_scope: str) -> dict[str, bool]:
    # GR00T's recipe trains the action head with its backbone frozen.
    tune_backbone = scope == "backbone" or (scope == "action_head" and outside_scope == "personal")
    return {
        "tune_llm": tune_backbone,
        "tune_visual": tune_backbone,
        "tune_projector": True,
        "tune_diffusion_model": True,
        "tune_vlln": True,
    }


SMOLVLA = LerobotPolicyPlugin(
    "smolvla",
    action_head=(
        "model.vlm_with_expert.lm_expert.",
        "model.state_proj.",
        "model.action_in_proj.",
        "model.action_out_proj.",
        "model.action_time_mlp_in.",
        "model.action_time_mlp_out.",
    ),
    backbone=("model.vlm_with_expert.vlm.",),
    lora_targets=_LM_LORA_TARGETS,
    config_overrides=_vla_overrides,
    base_checkpoint="lerobot/smolvla_base",
    tiny="dvla.tiny.smolvla:build_tiny_smolvla",
)
PI05 = LerobotPolicyPlugin(
    "pi05",
    action_head=(
        "model.paligemma_with_expert.gemma_expert.",
        "model.action_in_proj.",
        "model.action_out_proj.",
        "model.time_mlp_in.",
        "model.time_mlp_out.",
    ),
    backbone=("model.paligemma_with_expert.paligemma.",),
    unused=(
        "model.paligemma_with_expert.paligemma.lm_head.",
        "model.paligemma_with_expert.gemma_expert.lm_head.",
    ),
    lora_targets=_GEMMA_LORA_TARGETS,
    config_overrides=_vla_overrides,
    base_checkpoint="lerobot/pi05_base",
    tiny="dvla.tiny.pi05:build_tiny_pi05",
)
GROOT = LerobotPolicyPlugin(
    "groot",
    action_head=("_groot_model.action_head.",),
    backbone=("_groot_model.backbone.",),
    # The DiT's diffusers attention (to_q/k/v, to_out.0) and feed-forward (ff.net.*).
    lora_targets=("to_q", "to_k", "to_v", "to_out.0", "proj", "ff.net.2"),
    lora_within="_groot_model.action_head.",
    # The per-embodiment encoders/decoders are CategorySpecificLinear (no nn.Linear to
    # adapt) and are what a new embodiment must learn: trained full-rank.
    lora_full_rank=(
        "_groot_model.action_head.state_encoder.",
        "_groot_model.action_head.action_encoder.",
        "_groot_model.action_head.action_decoder.",
    ),
    config_overrides=_groot_overrides,
    base_checkpoint="nvidia/GR00T-N1.7-3B",
    tiny="dvla.tiny.groot:build_tiny_groot",
)

# ------------------------------------------------------------------------- codecs
# Today's delta codec: the float32 delta rounded to bfloat16 (round to nearest even),
# then byte-shuffled and zstd-compressed by transfer.compression.
BF16 = CodecPlugin(
    Bf16CodecConfig, wire_dtype="bfloat16", lossless=True, title="bfloat16, lossless"
)
# The lossy codecs (common/delta_codecs.py): fixed-size records of bytes per block.
_LOSSY = "dvla.common.delta_codecs:build"
INT8 = CodecPlugin(
    Int8CodecConfig, wire_dtype="uint8", lossless=False, build=_LOSSY, title="block-wise int8"
)
INT4 = CodecPlugin(
    Int4CodecConfig, wire_dtype="uint8", lossless=False, build=_LOSSY, title="block-wise int4"
)
NF4 = CodecPlugin(
    Nf4CodecConfig, wire_dtype="uint8", lossless=False, build=_LOSSY, title="block-wise NF4"
)
TOPK = CodecPlugin(
    TopKCodecConfig, wire_dtype="uint8", lossless=False, build=_LOSSY, title="per-block top-k"
)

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
