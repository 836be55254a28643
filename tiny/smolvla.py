"""Tiny SmolVLA, offline (see ``dvla.tiny`` for the recipe of every policy).

SmolVLA reads ``vlm_model_name`` through ``AutoConfig``, ``AutoProcessor`` and
``AutoTokenizer``; ``out_dir/vlm`` holds a tiny ``SmolVLMConfig``, a tokenizer trained
here with SmolVLM's special tokens, and a ``SmolVLMProcessor``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dvla.tiny.parts import (
    TINY_CHUNK_SIZE,
    TINY_IMAGE_SIZE,
    dataset_meta,
    make_and_save,
    task_strings,
    train_bpe_tokenizer,
)

SMOLVLM_SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def write_tiny_smolvlm(vlm_dir: Path, tasks: list[str]) -> Path:
    """A SmolVLM directory (config, tokenizer, processor) that SmolVLA reads offline."""
    from transformers import SmolVLMConfig as _SmolVLMConfig

    config_cls: Any = _SmolVLMConfig  # its generated __init__ signature confuses mypy

    rows_cols = [f"<row_{r}_col_{c}>" for r in range(1, 4) for c in range(1, 4)]
    tok = train_bpe_tokenizer(vlm_dir, tasks, special=SMOLVLM_SPECIAL, extra_tokens=rows_cols)
    patch, scale = 16, 2
    config = config_cls(
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": TINY_IMAGE_SIZE,
            "patch_size": patch,
        },
        text_config={
            "model_type": "llama",
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "vocab_size": len(tok),
            "max_position_embeddings": 512,
            "rms_norm_eps": 1e-5,
            "pad_token_id": tok.pad_token_id,
        },
        scale_factor=scale,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
    )
    config.save_pretrained(vlm_dir)
    write_smolvlm_processor(
        vlm_dir, tok, TINY_IMAGE_SIZE, (TINY_IMAGE_SIZE // patch) ** 2 // scale**2
    )
    return vlm_dir


def write_smolvlm_processor(
    vlm_dir: Path, tokenizer: Any, image_size: int, image_seq_len: int
) -> None:
    """The SmolVLMProcessor SmolVLA loads (it only reads the tokenizer's token ids)."""
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    edge = {"longest_edge": image_size}
    image_proc = SmolVLMImageProcessor(do_image_splitting=False, size=edge, max_image_size=edge)
    video_proc = SmolVLMVideoProcessor(size=edge, max_image_size=edge)
    SmolVLMProcessor(
        image_processor=image_proc,
        tokenizer=tokenizer,
        video_processor=video_proc,
        image_seq_len=image_seq_len,
    ).save_pretrained(vlm_dir)


def build_tiny_smolvla(out_dir: Path, dataset: Path) -> Path:
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    meta = dataset_meta(dataset)
    vlm_dir = write_tiny_smolvlm(out_dir / "vlm", task_strings(meta)).resolve()
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        resize_imgs_with_padding=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        num_vlm_layers=4,
        chunk_size=TINY_CHUNK_SIZE,
        n_action_steps=TINY_CHUNK_SIZE,
        train_expert_only=False,
        freeze_vision_encoder=False,
        device="cpu",
        push_to_hub=False,
    )
    return make_and_save(cfg, meta, out_dir)
