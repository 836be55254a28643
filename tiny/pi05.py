"""Tiny pi0.5, offline (see ``dvla.tiny`` for the recipe of every policy).

pi0.5's sizes are code, not configuration; ``pi05_sizes``
(``dvla.client.backends.lerobot_sidecar``) substitutes the tiny ones below for the time
the model is built. Both Gemmas keep 8 attention heads (``compute_layer_complete``
reshapes attention to 8 heads) and one head_dim (their attention is computed jointly).
The sizes are written to the sidecar next to ``config.json`` so that every loader
rebuilds the model with them (``build_context``), anywhere.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dvla.client.backends.lerobot_sidecar import pi05_sizes, write_sidecar
from dvla.tiny.parts import (
    TINY_CHUNK_SIZE,
    TINY_IMAGE_SIZE,
    dataset_meta,
    make_and_save,
    task_strings,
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
def local_tokenizer(tokenizer_dir: Path) -> Iterator[None]:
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


def write_tiny_sizes(out_dir: Path, tasks: list[str]) -> tuple[dict[str, Any], Path]:
    """Train ``out_dir/tokenizer`` on ``tasks`` and write the tiny sizes' sidecar.

    Returns the sizes (for ``pi05_sizes``) and the tokenizer directory (for
    ``local_tokenizer``).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    tok_dir = (out_dir / "tokenizer").resolve()
    tok = train_bpe_tokenizer(tok_dir, tasks, bos="<bos>")
    spec = {"policy": "pi05", "gemmas": TINY_GEMMAS, "vision": TINY_VISION, "vocab_size": len(tok)}
    write_sidecar(out_dir, spec)
    return spec, tok_dir


def build_tiny_pi05(out_dir: Path, dataset: Path) -> Path:
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    meta = dataset_meta(dataset)
    spec, tok_dir = write_tiny_sizes(out_dir, task_strings(meta))
    cfg = PI05Config(
        chunk_size=TINY_CHUNK_SIZE,
        n_action_steps=TINY_CHUNK_SIZE,
        image_resolution=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        tokenizer_max_length=64,
        device="cpu",
        push_to_hub=False,
    )
    with pi05_sizes(spec), local_tokenizer(tok_dir):
        return make_and_save(cfg, meta, out_dir)
