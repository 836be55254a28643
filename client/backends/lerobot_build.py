"""A site's pretrained policy and processors for its data, as lerobot-train builds them.

The order is lerobot-train's: the policy config from the checkpoint (or, for a raw GR00T
checkpoint, a ``GrootConfig`` naming it: ``groot_raw``), then ``make_policy(cfg,
ds_meta=meta, rename_map=...)``, which takes the action feature from the dataset (a
7-d LIBERO action out of a checkpoint published with 6- or 32-d ones), then the
processors with ``RenameObservationsProcessorStep`` carrying ``backend.rename_map`` and
the normalizer carrying the dataset's statistics. What the data lacks after renaming is
refused first (``lerobot_features``), before a weight is loaded.

The pre-processor holds the map, so whatever runs it (training, the hold-out loss, the
exported policy's ``policy_preprocessor.json`` and thus LIBERO evaluation, which sees the
dataset's own keys) renames the same way.
"""

from __future__ import annotations

from typing import Any

from dvla.client.backends import groot_raw
from dvla.client.backends.lerobot_features import check_site_features
from dvla.client.backends.lerobot_policies import (
    check_weights_match,
    load_policy_config,
    load_processors,
    scope_config_overrides,
    spec_for,
)
from dvla.client.backends.lerobot_scopes import freeze_unused, inject_lora, resolve_scope
from dvla.client.backends.lerobot_sidecar import build_context
from dvla.client.hub import backbone_repos, hub_access
from dvla.common.config import LerobotBackendConfig, LoraConfig
from dvla.common.logs import prints_to_log


def site_policy_config(cfg: LerobotBackendConfig, device: str):  # -> PreTrainedConfig
    """The policy config for ``cfg.scope`` on ``device``, with ``cfg.empty_cameras``."""
    overrides = scope_config_overrides(cfg.policy, cfg.scope, cfg.outside_scope)
    if cfg.policy == "groot" and device != "cuda":
        # GrootPolicy.forward autocasts to bf16 on any device when use_bf16 is set; the
        # recipe's bf16 is a CUDA recipe, and CPU bf16 matmuls are slow and lossy.
        overrides["use_bf16"] = False
    if cfg.empty_cameras:
        if cfg.policy == "groot":
            raise ValueError(
                "backend.empty_cameras is set but GR00T has no empty-camera padding "
                "(it reads the cameras the data has); set it only for smolvla or pi05"
            )
        overrides["empty_cameras"] = cfg.empty_cameras
    if cfg.policy == "groot" and groot_raw.is_raw_groot(cfg.pretrained):
        return groot_raw.raw_groot_config(cfg.pretrained, overrides, device)
    return load_policy_config(cfg.pretrained, policy=cfg.policy, device=device, overrides=overrides)


def _make_policy(cfg: LerobotBackendConfig, pcfg: Any, meta: Any):  # -> PreTrainedPolicy
    from lerobot.policies.factory import get_policy_class, make_policy

    # lerobot cross-checks the cameras itself only without a rename map (as lerobot-train).
    with build_context(cfg.pretrained), prints_to_log("lerobot"):
        if meta is None:  # no dataset here (an export elsewhere): the checkpoint's features
            policy = get_policy_class(pcfg.type).from_pretrained(cfg.pretrained, config=pcfg)
        else:
            policy = make_policy(pcfg, ds_meta=meta, rename_map=dict(cfg.rename_map) or None)
    if pcfg.pretrained_path is not None:
        check_weights_match(policy, cfg.pretrained)
    return policy


def _processors(cfg: LerobotBackendConfig, pcfg: Any, meta: Any):
    from lerobot.processor.rename_processor import RenameObservationsProcessorStep, rename_stats

    rename_map = dict(cfg.rename_map)
    stats = None if meta is None else rename_stats(meta.stats, rename_map)
    if pcfg.pretrained_path is None:
        # A raw GR00T checkpoint: new pipelines from the GrootConfig, which read the
        # checkpoint's sidecars through base_model_path (lerobot-train's path for
        # --policy.type=groot --policy.base_model_path=...).
        from lerobot.policies.factory import make_pre_post_processors

        pre, post = make_pre_post_processors(pcfg, dataset_stats=stats)
        backbone = groot_raw.backbone_name(cfg.pretrained)
        if backbone:
            groot_raw.point_vlm_encode(pre, backbone)
    else:
        pre, post = load_processors(pcfg, cfg.pretrained, stats)
    steps = [s for s in pre.steps if isinstance(s, RenameObservationsProcessorStep)]
    if rename_map and not steps:
        raise ValueError(
            f"backend.rename_map is set but the {pcfg.type} pre-processor of "
            f"{cfg.pretrained} has no rename step to carry it"
        )
    for step in steps:
        step.rename_map = rename_map
    return pre, post


def build_site_policy(cfg: LerobotBackendConfig, device: str, meta: Any = None, seed: int = 0):
    """(policy, pcfg, pre, post, layout) of ``cfg`` for a dataset's ``meta`` (None: none
    readable here; the checkpoint's own features and statistics are kept)."""
    spec = spec_for(cfg.policy)
    with hub_access(f"the {cfg.policy} checkpoint", cfg.pretrained, _SET_PRETRAINED):
        pcfg = site_policy_config(cfg, device)
    if meta is not None:
        check_site_features(
            pcfg, meta.features, cfg.rename_map, cfg.empty_cameras, source=f"dataset {meta.root}"
        )
    if meta is None and pcfg.pretrained_path is None:
        raise ValueError(
            f"{cfg.pretrained} is a raw GR00T checkpoint, whose cameras, state and action "
            "come from the dataset (make_policy(cfg, ds_meta=...)); the dataset "
            "(data.repo_id / data.root) must be readable here"
        )
    repos = _hub_repos(cfg, pcfg)
    with hub_access(f"the {cfg.policy} policy's weights or backbone", repos, _SET_PRETRAINED):
        policy = _make_policy(cfg, pcfg, meta)
    freeze_unused(policy, spec)
    if cfg.scope == "lora":
        inject_lora(policy, spec, cfg.lora or LoraConfig(), seed=seed)
        policy.to(device)
    layout = resolve_scope(policy, spec, cfg.scope, cfg.outside_scope)
    with hub_access(f"the {cfg.policy} policy's processors or tokenizer", repos, _SET_PRETRAINED):
        pre, post = _processors(cfg, pcfg, meta)
    return policy, pcfg, pre, post, layout


_SET_PRETRAINED = "set backend.pretrained to a local pretrained directory or a hub id"


def _hub_repos(cfg: LerobotBackendConfig, pcfg: Any) -> list[str]:
    """The checkpoint and the backbone/tokenizer repos building ``cfg``'s policy reads."""
    fields = dict(vars(pcfg))
    if cfg.policy == "groot":
        fields["model_name"] = groot_raw.backbone_name(cfg.pretrained)
    return [cfg.pretrained, *(repo for _, repo in backbone_repos(cfg.policy, fields))]
