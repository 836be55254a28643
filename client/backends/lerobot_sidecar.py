"""Sizes a checkpoint keeps next to its ``config.json``, because lerobot reads them from code.

pi0.5's sizes are code, not configuration: ``get_gemma_config`` knows only gemma_300m and
gemma_2b, the SigLIP vision tower and the 257,152-token vocabulary are set inside
``PaliGemmaWithExpertModel.__init__``. A pi0.5 built with other sizes (the tiny one of
``decent-vla make-tiny``, ``dvla.tiny.pi05``) writes them to ``dvla_tiny.json``
next to ``config.json``; every loader builds the model inside ``build_context``, which
substitutes them again, and an export copies the file (``copy_sidecar``). A published
checkpoint has no sidecar: ``build_context`` is then a no-op.

The substitution happens at three points of ``lerobot.policies.pi05.modeling_pi05``: the
size function and the two Gemma classes it instantiates (whose configs get the vision
tower and vocabulary of the sidecar).
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# The name the checkpoints already built carry; changing it orphans their sizes.
SIDECAR_FILE = "dvla_tiny.json"


def write_sidecar(out_dir: Path, spec: dict[str, Any]) -> Path:
    """Write ``spec`` (``policy`` and that policy's sizes) next to ``out_dir/config.json``."""
    path = Path(out_dir) / SIDECAR_FILE
    path.write_text(json.dumps(spec, indent=1))
    return path


def copy_sidecar(pretrained: str | Path, out_dir: Path) -> bool:
    """Copy ``pretrained``'s sidecar (if it has one) into ``out_dir``; whether it had."""
    sidecar = Path(pretrained) / SIDECAR_FILE
    if not sidecar.is_file():
        return False
    shutil.copy2(sidecar, Path(out_dir) / SIDECAR_FILE)
    return True


def build_context(pretrained: str | Path):  # -> contextlib.AbstractContextManager
    """The context a pretrained directory must be (re)built in: a no-op for real models."""
    sidecar = Path(pretrained) / SIDECAR_FILE
    if not sidecar.is_file():
        return contextlib.nullcontext()
    spec = json.loads(sidecar.read_text())
    if spec.get("policy") == "pi05":
        return pi05_sizes(spec)
    return contextlib.nullcontext()


@contextlib.contextmanager
def pi05_sizes(spec: dict[str, Any]) -> Iterator[None]:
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
