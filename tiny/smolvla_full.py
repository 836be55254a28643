"""Full-size SmolVLA (0.45 B), offline, random weights: the real architecture, no hub.

lerobot's SmolVLA reads its backbone ``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``
through ``AutoConfig`` / ``AutoProcessor`` / ``AutoTokenizer``; that config is not readable
offline, so ``out_dir/vlm`` holds a ``SmolVLMConfig`` written here with the published
dimensions, next to a tokenizer trained here with SmolVLM's special tokens and a
``SmolVLMProcessor`` (as ``smolvla.py`` does for the tiny one). Only the tokenizer is
small: the text model keeps SmolVLM2's 49,280-row embedding and LM head, so every
parameter count and every byte a site holds is the real model's. SmolVLA's own defaults
do the rest (``num_vlm_layers`` 16, ``expert_width_multiplier`` 0.75, 512 px padded
images); built with ``train_expert_only=False`` and ``freeze_vision_encoder=False``, the
paper's full fine-tuning (Table II: 0.40 B trainable of 0.45 B).

For sizing and memory benches (``bench/real_size_round.py``), not for the suite: one
policy is 1.8 GB of fp32 weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dvla.tiny.parts import dataset_meta, make_and_save, task_strings, train_bpe_tokenizer
from dvla.tiny.smolvla import SMOLVLM_SPECIAL, write_smolvlm_processor

# HuggingFaceTB/SmolVLM2-500M-Video-Instruct's config.json (published): a SmolLM2-360M
# style Llama text model and a SigLIP base/16 vision tower at 512 px, pixel shuffle 4.
# experiment/payload.py's meta-device count uses it too, with the hub tokenizer's
# image_token_id (49190); a build here takes the local tokenizer's.
SMOLVLM2_500M: dict[str, Any] = {
    "scale_factor": 4,
    "tie_word_embeddings": False,
    "text_config": {
        "model_type": "llama",
        "hidden_size": 960,
        "intermediate_size": 2560,
        "num_hidden_layers": 32,
        "num_attention_heads": 15,
        "num_key_value_heads": 5,
        "head_dim": 64,
        "vocab_size": 49280,
        "max_position_embeddings": 8192,
        "rms_norm_eps": 1e-5,
        "rope_theta": 100000.0,
        "tie_word_embeddings": False,
    },
    "vision_config": {
        "hidden_size": 768,
        "intermediate_size": 3072,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "image_size": 512,
        "patch_size": 16,
    },
}

# Instructions for the tokenizer of a build without a dataset (the meta-device count); a
# real build trains it on its dataset's tasks.
_LIBERO_TASKS = ["pick up the black bowl and place it on the plate", "open the top drawer"]


def write_full_smolvlm(vlm_dir: Path, tasks: list[str]) -> Path:
    """A SmolVLM2-500M directory (config, tokenizer, processor) that SmolVLA reads offline."""
    from transformers import SmolVLMConfig as _SmolVLMConfig

    config_cls: Any = _SmolVLMConfig  # its generated __init__ signature confuses mypy

    rows_cols = [f"<row_{r}_col_{c}>" for r in range(1, 7) for c in range(1, 7)]
    tok = train_bpe_tokenizer(vlm_dir, tasks, special=SMOLVLM_SPECIAL, extra_tokens=rows_cols)
    text, vision = SMOLVLM2_500M["text_config"], SMOLVLM2_500M["vision_config"]
    # The tokenizer's ids must index the 49,280-row embedding: a 512-token BPE does.
    assert len(tok) <= text["vocab_size"]
    config = config_cls(
        **{**SMOLVLM2_500M, "text_config": {**text, "pad_token_id": tok.pad_token_id}},
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
    )
    config.save_pretrained(vlm_dir)
    size, patch = vision["image_size"], vision["patch_size"]
    write_smolvlm_processor(
        vlm_dir, tok, size, (size // patch) ** 2 // SMOLVLM2_500M["scale_factor"] ** 2
    )
    return vlm_dir


def full_smolvla_config(vlm_dir: Path) -> Any:
    """SmolVLA's own defaults over the local backbone, full fine-tuning (paper Table II)."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    return SmolVLAConfig(
        vlm_model_name=str(Path(vlm_dir).resolve()),
        load_vlm_weights=False,
        train_expert_only=False,
        freeze_vision_encoder=False,
        device="cpu",
        push_to_hub=False,
    )


def count_full_smolvla_meta(vlm_dir: Path) -> dict[str, int]:
    """Parameter counts of the full-size policy built on the meta device (no memory):
    ``total``, ``expert`` (the action expert) and ``trainable`` (what SmolVLA leaves
    unfrozen with this config)."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from dvla.common.logs import prints_to_log

    cfg = full_smolvla_config(vlm_dir)
    cfg.input_features = {
        "observation.images.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64)),
        "observation.images.image2": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
    }
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    with torch.device("meta"), prints_to_log("lerobot"):
        policy = SmolVLAPolicy(cfg)
    params = list(policy.named_parameters())
    return {
        "total": sum(p.numel() for _, p in params),
        "expert": sum(p.numel() for n, p in params if ".lm_expert." in n),
        "trainable": sum(p.numel() for _, p in params if p.requires_grad),
    }


def build_full_smolvla(out_dir: Path, dataset: Path) -> Path:
    """Write a full-size, randomly initialised SmolVLA pretrained directory for ``dataset``."""
    meta = dataset_meta(dataset)
    out_dir = Path(out_dir)
    vlm_dir = write_full_smolvlm(out_dir / "vlm", task_strings(meta))
    # SmolVLA's default 50-step action chunk, as lerobot-train would train it.
    return make_and_save(full_smolvla_config(vlm_dir), meta, out_dir)


def meta_tasks() -> list[str]:
    """Instructions for a tokenizer when no dataset is at hand (the meta-device count)."""
    return list(_LIBERO_TASKS)
