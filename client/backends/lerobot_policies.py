"""What differs between the lerobot policies a site can federate, in one table.

Module prefixes are the real module names of lerobot 0.6.1 (FACTS.md, "Module prefixes").
Loading goes through lerobot's own ``PreTrainedConfig.from_pretrained`` /
``<Policy>.from_pretrained`` and lerobot's own processor pipelines; this module only
decides the configuration overrides a scope needs and where each scope's tensors live.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvla.client.backends.lerobot_sidecar import build_context

SCOPES = ("full", "action_head", "backbone", "lora")
# The paper's LoRA: "attention and MLP projections", r=64. Its Table II counts are
# reproduced by (a) for pi0.5, openpi's Gemma LoRA names (q/k/v/o, gate/up/down; they also
# match SigLIP's q/k/v): 118 M = 0.12 B; (b) for SmolVLA, every attention and MLP
# projection, SigLIP's out_proj and fc1/fc2 included: 41.6 M = 0.04 B (without them
# 34.6 M = 0.03 B).
_GEMMA_LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
_LM_LORA_TARGETS = (*_GEMMA_LORA_TARGETS, "out_proj", "fc1", "fc2")


@dataclass(frozen=True)
class PolicySpec:
    name: str
    # Prefixes of the action head (expert + action/state/time projections) and backbone.
    action_head: tuple[str, ...]
    backbone: tuple[str, ...]
    # Parameters no loss ever reaches (pi0.5's two LM heads): frozen, never federated.
    unused: tuple[str, ...] = ()
    # Default LoRA target module names (peft ``target_modules``).
    lora_targets: tuple[str, ...] = _LM_LORA_TARGETS
    # Only modules under this prefix get adapters (None: the whole policy).
    lora_within: str | None = None
    # Modules trained full-rank next to the adapters in the LoRA scope.
    lora_full_rank: tuple[str, ...] = ()


POLICY_SPECS: dict[str, PolicySpec] = {
    "smolvla": PolicySpec(
        name="smolvla",
        action_head=(
            "model.vlm_with_expert.lm_expert.",
            "model.state_proj.",
            "model.action_in_proj.",
            "model.action_out_proj.",
            "model.action_time_mlp_in.",
            "model.action_time_mlp_out.",
        ),
        backbone=("model.vlm_with_expert.vlm.",),
    ),
    "pi05": PolicySpec(
        name="pi05",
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
    ),
    "groot": PolicySpec(
        name="groot",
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
    ),
}
POLICIES: tuple[str, ...] = tuple(POLICY_SPECS)


def spec_for(policy: str) -> PolicySpec:
    if policy not in POLICY_SPECS:
        raise ValueError(f"unknown lerobot policy {policy!r}; valid: {', '.join(POLICIES)}")
    return POLICY_SPECS[policy]


def scope_config_overrides(
    policy: str, scope: str, outside_scope: str = "personal"
) -> dict[str, Any]:
    """Config fields that make the policy train what ``scope`` needs.

    full: the policy's fine-tuning recipe (SmolVLA and pi0.5 train the whole model, as the
    paper does; GR00T trains the action head with its backbone frozen). action_head and
    backbone with ``outside_scope: personal``: every site fully fine-tunes (paper Table
    III), so nothing is frozen by config; with ``frozen`` the rest is frozen (after
    loading, by resolve_scope). lora: the backend freezes the base after the adapters.
    """
    if scope not in SCOPES:
        raise ValueError(f"unknown scope {scope!r}; valid: {', '.join(SCOPES)}")
    if policy in ("smolvla", "pi05"):
        return {"train_expert_only": False, "freeze_vision_encoder": False}
    if policy == "groot":
        tune_backbone = scope == "backbone" or (
            scope == "action_head" and outside_scope == "personal"
        )
        return {
            "tune_llm": tune_backbone,
            "tune_visual": tune_backbone,
            "tune_projector": True,
            "tune_diffusion_model": True,
            "tune_vlln": True,
        }
    raise ValueError(f"unknown lerobot policy {policy!r}; valid: {', '.join(POLICIES)}")


def load_policy_config(
    pretrained: str, *, policy: str, device: str, overrides: dict[str, Any] | None = None
):  # -> PreTrainedConfig
    import lerobot.policies.factory  # noqa: F401  (registers the policy config classes)
    from lerobot.configs.policies import PreTrainedConfig

    from dvla.client.vlm_bundle import register_bundled

    register_bundled(pretrained)  # an export moved here: its vlm/ into this hub cache
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    if cfg.type != policy:
        raise ValueError(
            f"{pretrained} holds a {cfg.type!r} policy but backend.policy is "
            f"{policy!r}; set backend.policy: {cfg.type}"
        )
    for key, value in (overrides or {}).items():
        setattr(cfg, key, value)
    cfg.device = device
    cfg.pretrained_path = Path(pretrained) if Path(pretrained).is_dir() else pretrained
    return cfg


def load_policy(pretrained: str, cfg):  # -> PreTrainedPolicy
    """``<Policy>.from_pretrained`` with ``cfg`` (its weights, the given config)."""
    from lerobot.policies.factory import get_policy_class

    from dvla.common.logs import prints_to_log

    policy_cls = get_policy_class(cfg.type)
    # lerobot prints "Loading weights from local directory" and the like: log lines.
    with build_context(pretrained), prints_to_log("lerobot"):
        policy = policy_cls.from_pretrained(pretrained, config=cfg)
    check_weights_match(policy, pretrained)
    return policy


def check_weights_match(policy, pretrained: str) -> None:
    """Fail when the checkpoint's tensors do not fit the built policy.

    pi0.5's ``from_pretrained`` catches load errors and returns the randomly initialized
    model; a tiny checkpoint loaded without its size context would train from noise.
    Only the safetensors header is read (no weights).
    """
    from safetensors import safe_open

    weights = Path(pretrained) / "model.safetensors"
    if not weights.is_file():
        return  # a hub id: lerobot resolved the file itself
    state = policy.state_dict()
    with safe_open(str(weights), framework="pt") as f:
        for key in f.keys():  # noqa: SIM118  (safe_open has no __iter__)
            shape = tuple(f.get_slice(key).get_shape())
            if key not in state or tuple(state[key].shape) != shape:
                got = tuple(state[key].shape) if key in state else "no such tensor"
                raise ValueError(
                    f"{weights}: tensor {key!r} {list(shape)} does not fit the "
                    f"built {policy.name} policy ({got}); a tiny checkpoint "
                    "must be loaded inside dvla.client.backends.lerobot_sidecar.build_context"
                )


def load_processors(cfg, pretrained: str, dataset_stats: dict | None):
    """lerobot's pre/post-processors for ``cfg``, as lerobot's fine-tuning makes them.

    With processor files in ``pretrained``: those pipelines, with the normalizer's stats
    replaced by ``dataset_stats`` when given (what lerobot-train does when fine-tuning).
    Without: new pipelines from the config and ``dataset_stats``.
    """
    from lerobot.policies.factory import make_pre_post_processors

    has_files = (
        Path(pretrained).is_dir() and (Path(pretrained) / "policy_preprocessor.json").exists()
    )
    if not Path(pretrained).is_dir() or has_files:
        pre_over: dict[str, Any] = {"device_processor": {"device": str(cfg.device)}}
        post_over: dict[str, Any] = {}
        if dataset_stats is not None:
            features = {**cfg.input_features, **cfg.output_features}
            pre_over["normalizer_processor"] = {
                "stats": dataset_stats,
                "features": features,
                "norm_map": cfg.normalization_mapping,
            }
            post_over["unnormalizer_processor"] = {
                "stats": dataset_stats,
                "features": cfg.output_features,
                "norm_map": cfg.normalization_mapping,
            }
        with build_context(pretrained):
            return make_pre_post_processors(
                cfg,
                pretrained_path=pretrained,
                dataset_stats=dataset_stats,
                preprocessor_overrides=pre_over,
                postprocessor_overrides=post_over,
            )
    if dataset_stats is None:
        raise ValueError(
            f"{pretrained} has no policy_preprocessor.json and no dataset "
            "statistics were given; the policy cannot be normalized"
        )
    with build_context(pretrained):
        return make_pre_post_processors(cfg, dataset_stats=dataset_stats)


def uses_bf16_autocast(cfg) -> bool:
    """Whether the policy's training recipe runs under bf16 autocast (on CUDA only)."""
    if cfg.type == "groot":
        return bool(getattr(cfg, "use_bf16", False))
    if cfg.type == "pi05":
        return getattr(cfg, "dtype", "float32") == "bfloat16"
    return bool(getattr(cfg, "use_amp", False))
