"""GR00T N1.x checkpoints as NVIDIA publishes them, loaded the way lerobot loads them.

``nvidia/GR00T-N1.7-3B`` is no lerobot checkpoint: its ``config.json`` is a transformers
``GR00TN17Config`` (``model_type: Gr00tN1d7``, no lerobot ``type``) beside sharded
weights and Isaac-GR00T's sidecars (``processor_config.json``, ``statistics.json``,
``embodiment_id.json``). ``PreTrainedConfig.from_pretrained`` cannot read it; lerobot
builds a ``GrootConfig`` whose ``base_model_path`` names it (``lerobot-train
--policy.type=groot --policy.base_model_path=...``), a fresh ``GrootPolicy`` whose
``GR00TN17.from_pretrained`` loads the weights, and processors made from the checkpoint
(``make_pre_post_processors(cfg, pretrained_path=<raw>)``, which reads the sidecars).

Two values lerobot does not read from the checkpoint are taken from it here, because a
``GrootConfig`` that disagrees with the model breaks it: the padded state/action dims
(``max_state_dim`` / ``max_action_dim``, 132 for N1.7, the GrootConfig default) and the
action horizon (``chunk_size``, 40). The pre-processor's VLM-encode step hard-codes the
N1.7 backbone ``nvidia/Cosmos-Reason2-2B``; it is pointed at the backbone the checkpoint
names (``model_name``, the same id for NVIDIA's checkpoint).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def _config_json(pretrained: str) -> dict[str, Any] | None:
    """The checkpoint's config.json: a local directory's, else the hub cache's (offline
    when HF_HUB_OFFLINE is set); None when neither has one."""
    local = Path(pretrained) / "config.json"
    if local.is_file():
        return json.loads(local.read_text())
    if Path(pretrained).exists():
        return None
    try:
        from huggingface_hub import hf_hub_download

        return json.loads(Path(hf_hub_download(pretrained, "config.json")).read_text())
    except Exception:  # no cache and no hub: let lerobot's own loader say why
        return None


def is_raw_groot(pretrained: str) -> bool:
    """Whether ``pretrained`` is a raw GR00T N1.7 checkpoint (config without lerobot type)."""
    from lerobot.policies.groot.configuration_groot import (
        GROOT_N1_7,
        _infer_groot_model_version_from_config,
        infer_groot_model_version,
    )

    config = _config_json(pretrained)
    if config is None:  # lerobot's own inference from the name (e.g. nvidia/GR00T-N1.7-3B)
        return infer_groot_model_version(pretrained) == GROOT_N1_7
    return "type" not in config and _infer_groot_model_version_from_config(config) == GROOT_N1_7


def raw_groot_config(pretrained: str, overrides: dict[str, Any], device: str):  # -> GrootConfig
    """The GrootConfig lerobot trains a raw checkpoint with, sized from the checkpoint."""
    from lerobot.policies.groot.configuration_groot import GrootConfig

    raw = _config_json(pretrained) or {}
    sized = {k: int(raw[k]) for k in ("max_state_dim", "max_action_dim") if raw.get(k) is not None}
    if raw.get("action_horizon") is not None:
        sized["chunk_size"] = sized["n_action_steps"] = int(raw["action_horizon"])
    cfg = GrootConfig(base_model_path=str(pretrained), device=device, push_to_hub=False, **sized)
    for key, value in overrides.items():
        setattr(cfg, key, value)
    return cfg


def backbone_name(pretrained: str) -> str | None:
    """The VLM backbone the raw checkpoint's model loads (its config's model_name)."""
    name = (_config_json(pretrained) or {}).get("model_name")
    return str(name) if name else None


def point_vlm_encode(preprocessor: Any, model_name: str) -> None:
    """Make GR00T's VLM-encode step tokenize with ``model_name`` (see module doc)."""
    from lerobot.policies.groot.processor_groot import GrootN17VLMEncodeStep

    steps = [s for s in preprocessor.steps if isinstance(s, GrootN17VLMEncodeStep)]
    if len(steps) != 1:
        raise RuntimeError(
            f"expected one GrootN17VLMEncodeStep in GR00T's pre-processor, found "
            f"{len(steps)}; lerobot's GR00T pipeline changed"
        )
    if steps[0].model_name != model_name:
        steps[0].model_name = model_name
        steps[0]._proc = None  # a processor cached for the old name
