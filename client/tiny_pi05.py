"""Tiny pi0.5, offline (see ``dvla.client.tiny`` for the recipe of every policy).

pi0.5's sizes are code, not configuration: ``get_gemma_config`` knows only gemma_300m and
gemma_2b, the SigLIP vision tower and the 257,152-token vocabulary are set inside
``PaliGemmaWithExpertModel.__init__``. ``tiny_pi05_sizes`` substitutes them for the time
the model is built, at three points of ``lerobot.policies.pi05.modeling_pi05``: the size
function and the two Gemma classes it instantiates (whose configs get the tiny vision
tower and vocabulary). Both Gemmas keep 8 attention heads (``compute_layer_complete``
reshapes attention to 8 heads) and one head_dim (their attention is computed jointly).
The sizes are written to ``dvla_tiny.json`` next to ``config.json`` so that the same
context rebuilds the model for ``from_pretrained`` anywhere.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dvla.client.tiny import (
    TINY_CHUNK_SIZE,
    TINY_IMAGE_SIZE,
    TINY_SIDECAR,
    _make_and_save,
    _task_strings,
    dataset_meta,
    train_bpe_tokenizer,
)

# Width, depth, mlp_dim, heads (8: see above), kv heads, head_dim (shared by both).
TINY_GEMMAS = {
    "gemma_2b": {
        "width": 64,
        "depth": 2,
        "mlp_dim": 128,
        "num_heads": 8,
        "num_kv_heads": 1,
        "head_dim": 8,
    },
    "gemma_300m": {
        "width": 32,
        "depth": 2,
        "mlp_dim": 64,
        "num_heads": 8,
        "num_kv_heads": 1,
        "head_dim": 8,
    },
}
TINY_VISION = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 1,
    "num_attention_heads": 2,
    "patch_size": 16,
}


@contextlib.contextmanager
def tiny_pi05_sizes(spec: dict[str, Any]) -> Iterator[None]:
    """Build pi0.5 with the sizes of ``spec`` (the sidecar's content) inside this block."""
    from lerobot.policies.pi05 import modeling_pi05 as m

    gemmas, vision, vocab = spec["gemmas"], spec["vision"], int(spec["vocab_size"])
    real_size_fn = m.get_gemma_config
    real_vlm_cls = m.PaliGemmaForConditionalGenerationWithPiGemma
    real_expert_cls = m.PiGemmaForCausalLM

    def size_fn(variant: str):
        if variant not in gemmas:
            raise ValueError(f"tiny pi0.5 knows variants {sorted(gemmas)}, got {variant!r}")
        return m.GemmaConfig(**gemmas[variant])

    def vlm_cls(config):
        for key, value in vision.items():
            setattr(config.vision_config, key, value)
        config.vision_config.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = vocab
        config._vocab_size = vocab  # what PaliGemma reads for its LM head
        return real_vlm_cls(config)

    def expert_cls(config):
        config.vocab_size = vocab
        return real_expert_cls(config=config)

    m.get_gemma_config = size_fn
    m.PaliGemmaForConditionalGenerationWithPiGemma = vlm_cls
    m.PiGemmaForCausalLM = expert_cls
    try:
        yield
    finally:
        m.get_gemma_config = real_size_fn
        m.PaliGemmaForConditionalGenerationWithPiGemma = real_vlm_cls
        m.PiGemmaForCausalLM = real_expert_cls


@contextlib.contextmanager
def _local_tokenizer(tokenizer_dir: Path) -> Iterator[None]:
    """Make the pi0.5 processor factory use ``tokenizer_dir`` for its hard-coded tokenizer."""
    from lerobot.policies.pi05 import processor_pi05 as p

    real_step = p.TokenizerProcessorStep

    def step(**kwargs: Any):
        return real_step(**{**kwargs, "tokenizer_name": str(tokenizer_dir)})

    p.TokenizerProcessorStep = step
    try:
        yield
    finally:
        p.TokenizerProcessorStep = real_step


def build_tiny_pi05(out_dir: Path, dataset: Path) -> Path:
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    meta = dataset_meta(dataset)
    tok_dir = (out_dir / "tokenizer").resolve()
    tok = train_bpe_tokenizer(tok_dir, _task_strings(meta), bos="<bos>")
    spec = {"policy": "pi05", "gemmas": TINY_GEMMAS, "vision": TINY_VISION, "vocab_size": len(tok)}
    (out_dir / TINY_SIDECAR).write_text(json.dumps(spec, indent=1))
    cfg = PI05Config(
        chunk_size=TINY_CHUNK_SIZE,
        n_action_steps=TINY_CHUNK_SIZE,
        image_resolution=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        tokenizer_max_length=64,
        device="cpu",
        push_to_hub=False,
    )
    with tiny_pi05_sizes(spec), _local_tokenizer(tok_dir):
        return _make_and_save(cfg, meta, out_dir)
