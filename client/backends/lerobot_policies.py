"""What differs between the lerobot policies a site can federate: their plugin specs.

Each policy is a ``LerobotPolicyPlugin`` of the registry (common/plugins.py; the
built-ins' in common/builtin_plugins.py, with the real module names of lerobot 0.6.1).
Loading goes through lerobot's own ``PreTrainedConfig.from_pretrained`` /
``<Policy>.from_pretrained`` and lerobot's own processor pipelines; this module only
decides the configuration overrides a scope needs and where each scope's tensors live.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dvla.client.backends.lerobot_sidecar import build_context
from dvla.common.plugins import LerobotPolicyPlugin, lerobot_policies, lerobot_policy

SCOPES = ("full", "action_head", "backbone", "lora")
# What the scope code calls a policy's spec.
type PolicySpec = LerobotPolicyPlugin


def policy_names() -> tuple[str, ...]:
    """The installed lerobot policies (``backend.policy``), by name."""
    return tuple(s.name for s in lerobot_policies())


def spec_for(policy: str) -> PolicySpec:
    spec = lerobot_policy(policy)
    if spec is None:
        raise ValueError(f"unknown lerobot policy {policy!r}; valid: {', '.join(policy_names())}")
    return spec


def scope_config_overrides(
    policy: str, scope: str, outside_scope: str = "personal"
) -> dict[str, Any]:
    """Config fields that make the policy train what ``scope`` needs (its plugin's
    ``config_overrides``).

    full: the policy's fine-tuning recipe (SmolVLA and pi0.5 train the whole model, as the
    paper does; GR00T trains the action head with its backbone frozen). action_head and
    backbone with ``outside_scope: personal``: every site fully fine-tunes (paper Table
    III), so nothing is frozen by config; with ``frozen`` the rest is frozen (after
    loading, by resolve_scope). lora: the backend freezes the base after the adapters.
    """
    if scope not in SCOPES:
        raise ValueError(f"unknown scope {scope!r}; valid: {', '.join(SCOPES)}")
    spec = spec_for(policy)
    spec.check_scope(scope)
    return dict(spec.config_overrides(scope, outside_scope)) if spec.config_overrides else {}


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
