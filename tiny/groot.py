"""Tiny GR00T N1.7, offline (see ``dvla.tiny`` for the recipe of every policy).

GR00T N1.7 builds from ``GrootConfig.base_model_path``, a raw ``GR00TN17`` checkpoint whose
config names its Qwen3-VL backbone (``model_name``). Both are written here:

- ``out_dir/vlm``: a tiny Qwen3-VL directory: ``Qwen3VLConfig`` (``config.json``), a BPE
  tokenizer with the vision start/pad/end tokens and a Qwen-style chat template, and the
  Qwen2-VL image / Qwen3-VL video processors that lerobot's VLM-encode step loads.
- ``out_dir/base``: ``GR00TN17(config, load_backbone_weights=False).save_pretrained``
  with tiny action-head sizes. ``max_state_dim`` / ``max_action_dim`` are 24: GrootConfig
  silently remaps the N1.5-era defaults (64 state / 32 action) to 132.

The pre-processor's VLM-encode step hard-codes ``nvidia/Cosmos-Reason2-2B``; it is
repointed to ``out_dir/vlm`` (and to tiny image sizes) before the processors are saved, so
the saved ``policy_preprocessor.json`` reloads offline.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dvla.tiny.parts import (
    TINY_CHUNK_SIZE,
    TINY_IMAGE_SIZE,
    dataset_meta,
    save_pretrained_dir,
    task_strings,
    train_bpe_tokenizer,
)

TINY_STATE_ACTION_DIM = 24
_VISION_TOKENS = {
    "vision_start_token": "<|vision_start|>",
    "vision_end_token": "<|vision_end|>",
    "image_token": "<|image_pad|>",
    "video_token": "<|video_pad|>",
}
_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for c in message['content'] %}{% if c['type'] == 'image' %}"
    "<|vision_start|><|image_pad|><|vision_end|>{% elif c['type'] == 'text' %}"
    "{{ c['text'] }}{% endif %}{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
# The DiT width (heads x head_dim) is input_embedding_dim; output_dim is hidden_size.
# GR00T feeds 56 px crops resized to 64 px: 4x4 patches of 16, merged 2x2 -> 4 tokens.
_IMAGE_TARGET = [TINY_IMAGE_SIZE, TINY_IMAGE_SIZE]
_IMAGE_CROP = [56, 56]


def write_tiny_qwen3_vl(vlm_dir: Path, tasks: list[str]) -> Path:
    from transformers import Qwen2VLImageProcessor
    from transformers import Qwen3VLConfig as _Qwen3VLConfig
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    tok = train_bpe_tokenizer(
        vlm_dir, tasks, special=_VISION_TOKENS, extra_tokens=["<|im_start|>", "<|im_end|>"]
    )
    tok.chat_template = _CHAT_TEMPLATE
    tok.save_pretrained(vlm_dir)
    ids = {k: tok.convert_tokens_to_ids(v) for k, v in _VISION_TOKENS.items()}
    config_cls: Any = _Qwen3VLConfig  # its generated __init__ signature confuses mypy
    config = config_cls(
        image_token_id=ids["image_token"],
        video_token_id=ids["video_token"],
        vision_start_token_id=ids["vision_start_token"],
        vision_end_token_id=ids["vision_end_token"],
        tie_word_embeddings=True,
        text_config={
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 3,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "vocab_size": len(tok),
            "max_position_embeddings": 2048,
            "rope_scaling": {
                "mrope_interleaved": True,
                "mrope_section": [4, 2, 2],
                "rope_type": "default",
            },
            "tie_word_embeddings": True,
            "pad_token_id": tok.pad_token_id,
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 64,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "num_position_embeddings": 256,
            "deepstack_visual_indexes": [0],
        },
    )
    config.save_pretrained(vlm_dir)
    pixels = {"shortest_edge": 32 * 32, "longest_edge": 128 * 128}
    Qwen2VLImageProcessor(
        size=pixels, patch_size=16, merge_size=2, temporal_patch_size=2
    ).save_pretrained(vlm_dir)
    Qwen3VLVideoProcessor(
        size=pixels, patch_size=16, merge_size=2, temporal_patch_size=2
    ).save_pretrained(vlm_dir)
    return vlm_dir


def write_tiny_gr00t_base(base_dir: Path, vlm_dir: Path) -> Path:
    import torch
    from lerobot.policies.groot.groot_n1_7 import GR00TN17, GR00TN17Config

    config = GR00TN17Config(
        model_name=str(vlm_dir),
        backbone_model_type="qwen",
        select_layer=2,
        backbone_embedding_dim=64,
        hidden_size=32,
        input_embedding_dim=32,
        max_state_dim=TINY_STATE_ACTION_DIM,
        max_action_dim=TINY_STATE_ACTION_DIM,
        action_horizon=TINY_CHUNK_SIZE,
        max_seq_len=64,
        max_num_embodiments=32,
        model_dtype="float32",
        dtype="float32",
        load_bf16=False,
        diffusion_model_cfg={
            "positional_embeddings": None,
            "num_layers": 2,
            "num_attention_heads": 2,
            "attention_head_dim": 16,
            "norm_type": "ada_norm",
            "dropout": 0.0,
            "final_dropout": True,
            "output_dim": 32,
            "interleave_self_attention": True,
        },
        vl_self_attention_cfg={
            "positional_embeddings": None,
            "num_layers": 1,
            "num_attention_heads": 2,
            "attention_head_dim": 32,
            "dropout": 0.0,
            "final_dropout": True,
        },
    )
    torch.manual_seed(0)
    GR00TN17(config, load_backbone_weights=False).save_pretrained(base_dir)
    return base_dir


def _repoint_vlm_encode(preprocessor, vlm_dir: Path) -> None:
    from lerobot.policies.groot.processor_groot import GrootN17VLMEncodeStep

    steps = [s for s in preprocessor.steps if isinstance(s, GrootN17VLMEncodeStep)]
    if len(steps) != 1:
        raise RuntimeError(
            f"expected one GrootN17VLMEncodeStep in GR00T's pre-processor, "
            f"found {len(steps)}; lerobot's pipeline changed"
        )
    steps[0].model_name = str(vlm_dir)
    steps[0].image_target_size = list(_IMAGE_TARGET)
    steps[0].image_crop_size = list(_IMAGE_CROP)


def build_tiny_groot(out_dir: Path, dataset: Path) -> Path:
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.policies.groot.configuration_groot import GrootConfig

    meta = dataset_meta(dataset)
    vlm_dir = write_tiny_qwen3_vl((out_dir / "vlm").resolve(), task_strings(meta))
    base_dir = write_tiny_gr00t_base((out_dir / "base").resolve(), vlm_dir)
    cfg = GrootConfig(
        base_model_path=str(base_dir),
        max_state_dim=TINY_STATE_ACTION_DIM,
        max_action_dim=TINY_STATE_ACTION_DIM,
        chunk_size=TINY_CHUNK_SIZE,
        n_action_steps=TINY_CHUNK_SIZE,
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    _repoint_vlm_encode(pre, vlm_dir)
    return save_pretrained_dir(policy, pre, post, out_dir)
