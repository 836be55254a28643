"""What one round moves over the wire, from the real full-size architectures (paper II/III).

Each policy is built at its published size on the ``meta`` device (shapes, no weights, no
download), with the same scope rules a site applies (``lerobot_scopes``), so the counts
are those of the code that trains, not of a hand-kept table. Sizes are those of the
policies' own defaults, which are the published base models':

- SmolVLA: ``SmolVLAConfig()`` over SmolVLM2-500M-Video-Instruct, whose config is not
  readable offline; its architecture numbers are embedded below (from the model's public
  ``config.json``; vision numbers not in that file are ``SmolVLMVisionConfig``'s
  defaults). A throwaway directory with that config and a stand-in tokenizer (the token
  ids SmolVLA reads, no vocabulary) lets lerobot's own constructor run.
- pi0.5: ``PI05Config()`` (PaliGemma gemma_2b + gemma_300m expert, 224 px).
- GR00T N1.7: ``GR00TN17Config()`` with lerobot's embedded Cosmos-Reason2-2B backbone
  config, wrapped under ``_groot_model`` as ``GrootPolicy`` holds it.

``bytes_per_direction`` is bfloat16: 2 bytes per scope parameter, each way, per round (the
paper's measure). ``payload_report`` adds what each direction moves under the experiment's
own codecs (experiment/codec_bytes.py): the upload under ``transfer.delta_codec``, the
download under ``transfer.broadcast_codec``, exact before zstd.
"""

from __future__ import annotations

import contextlib
import functools
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dvla.common.config import (
    ExperimentConfig,
    LerobotBackendConfig,
    LoraConfig,
    NumpyBackendConfig,
)
from dvla.experiment.codec_bytes import compression_note, direction_bytes

# Paper Table II (scope = full / lora) and Table III (shared / personal), in billions.
PAPER = {
    ("pi05", "full"): (3.62, None),
    ("pi05", "lora"): (0.12, None),
    ("pi05", "action_head"): (0.69, 2.92),
    ("pi05", "backbone"): (2.92, 0.69),
    ("groot", "full"): (1.62, None),
    ("groot", "lora"): (0.39, None),
    ("groot", "action_head"): (1.62, 1.52),
    ("groot", "backbone"): (1.52, 1.62),
    ("smolvla", "full"): (0.40, None),
    ("smolvla", "lora"): (0.04, None),
    ("smolvla", "action_head"): (0.10, 0.30),
    ("smolvla", "backbone"): (0.30, 0.10),
}

# The bytes the paper states (Table II); elsewhere 2 bytes x its parameter count.
PAPER_GB = {
    ("pi05", "full"): 7.24,
    ("groot", "full"): 3.24,
    ("groot", "action_head"): 3.24,
    ("smolvla", "full"): 0.81,
}

# Why a count legitimately differs from the paper's.
NOTES = {
    "pi05": "pi0.5 has two untied LM heads no loss reaches (PaliGemma 527 M, expert 263 M); "
    "dvla freezes and never sends them. The paper counts the expert's head in the "
    "action head and in full (0.26 B more).",
    "smolvla": "SmolVLA freezes its VLM lm_head (47 M), text-model norm and last kept VLM "
    "layer (9.8 M) even when training everything; dvla sends only trainable "
    "tensors. The paper's 0.40 B counts the frozen last layer and norm.",
    "groot": "GR00T's Qwen3 lm_head is tied to embed_tokens and counted once.",
}


def _write_smolvlm_stub(directory: Path) -> str:
    """A SmolVLM directory with the full-size config and a stand-in tokenizer."""
    from transformers import SmolVLMConfig as _SmolVLMConfig

    config_cls: Any = _SmolVLMConfig  # its generated __init__ signature confuses mypy

    from dvla.tiny.parts import train_bpe_tokenizer
    from dvla.tiny.smolvla import SMOLVLM_SPECIAL, write_smolvlm_processor
    from dvla.tiny.smolvla_full import SMOLVLM2_500M

    tok = train_bpe_tokenizer(directory, ["stand-in"], vocab_size=300, special=SMOLVLM_SPECIAL)
    config_cls(**SMOLVLM2_500M, image_token_id=49190).save_pretrained(directory)
    write_smolvlm_processor(directory, tok, 512, 64)  # 512 px, 64 tokens per image
    return str(directory)


def _libero_features(cfg) -> None:
    from lerobot.configs import FeatureType, PolicyFeature

    cfg.input_features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}


@contextlib.contextmanager
def full_size_policy(policy: str, scope: str, outside_scope: str = "personal") -> Iterator[Any]:
    """The full-size policy on the meta device, trainable as a site trains ``scope``."""
    import torch

    from dvla.client.backends.lerobot_policies import scope_config_overrides

    overrides = scope_config_overrides(policy, scope, outside_scope)
    with tempfile.TemporaryDirectory() as tmp, torch.device("meta"):
        if policy == "smolvla":
            from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
            from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

            cfg = SmolVLAConfig(
                vlm_model_name=_write_smolvlm_stub(Path(tmp)),
                load_vlm_weights=False,
                device="cpu",
                **overrides,
            )
            _libero_features(cfg)
            yield SmolVLAPolicy(cfg)
        elif policy == "pi05":
            from lerobot.policies.pi05.configuration_pi05 import PI05Config
            from lerobot.policies.pi05.modeling_pi05 import PI05Policy

            cfg = PI05Config(device="cpu", **overrides)
            _libero_features(cfg)
            cfg.device = "meta"  # PI05Policy moves itself to config.device
            yield PI05Policy(cfg)
        elif policy == "groot":
            yield _full_size_groot(overrides)
        else:
            raise ValueError(f"unknown policy {policy!r}; valid: smolvla, pi05, groot")


def _full_size_groot(overrides: dict[str, Any]):
    from lerobot.policies.groot.groot_n1_7 import GR00TN17, GR00TN17Config
    from torch import nn

    config = GR00TN17Config(tune_llm=overrides["tune_llm"], tune_visual=overrides["tune_visual"])
    holder = nn.Module()  # GrootPolicy's attribute name, so the scope prefixes apply
    holder._groot_model = GR00TN17(config, load_backbone_weights=False)
    return holder


@functools.lru_cache(maxsize=32)  # building a full-size policy, even on meta, takes seconds
def count_scope(
    policy: str, scope: str, lora: LoraConfig | None = None, outside_scope: str = "personal"
) -> dict[str, int]:
    """Scope and personal parameter counts of the full-size ``policy``."""
    from dvla.client.backends.lerobot_policies import spec_for
    from dvla.client.backends.lerobot_scopes import freeze_unused, inject_lora, resolve_scope

    spec = spec_for(policy)
    with full_size_policy(policy, scope, outside_scope) as module:
        freeze_unused(module, spec)
        if scope == "lora":
            inject_lora(module, spec, lora or LoraConfig(), seed=0)
        layout = resolve_scope(module, spec, scope, outside_scope)
        total = sum(p.numel() for p in module.parameters())
        base = sum(p.numel() for n, p in module.named_parameters() if ".lora_" not in n)
    return {
        "scope_params": layout.manifest.numel,
        "personal_params": sum(p.numel() for p in layout.personal.values()),
        "total_params": total,
        "base_params": base,
        "scope_tensors": len(layout.manifest),
    }


def payload_report(exp: ExperimentConfig) -> dict[str, Any]:
    """Per-round payload of the experiment's policy and scope, against the paper, and
    each direction's bytes under the experiment's codecs (``directions``)."""
    cfg = exp.backend
    if isinstance(cfg, NumpyBackendConfig):
        rep = _numpy_report(cfg)
    elif isinstance(cfg, LerobotBackendConfig):
        rep = scope_report(cfg.policy, cfg.scope, cfg.lora, cfg.outside_scope)
    else:
        raise ValueError(f"payload_report needs a lerobot or numpy backend, got {cfg.name!r}")
    return {
        **rep,
        "directions": direction_bytes(exp, rep["scope_params"]),
        "compression_note": compression_note(exp),
    }


def _numpy_report(cfg: NumpyBackendConfig) -> dict[str, Any]:
    """The numpy test backend's scope: its shapes, all federated; no paper row."""
    from dvla.common.numpy_scope import scope_manifest

    manifest = scope_manifest(cfg)
    n = manifest.numel
    return {
        "policy": "numpy",
        "scope": "full",
        "scope_params": n,
        "personal_params": 0,
        "total_params": n,
        "base_params": n,
        "scope_tensors": len(manifest),
        "bytes_per_direction": 2 * n,
        "paper_scope_b": None,
        "paper_personal_b": None,
        "paper_bytes_per_direction": None,
        "note": "",
    }


def scope_report(
    policy: str, scope: str, lora: LoraConfig | None = None, outside_scope: str = "personal"
) -> dict[str, Any]:
    counts = count_scope(policy, scope, lora, outside_scope)
    paper_scope, paper_personal = PAPER.get((policy, scope), (None, None))
    return {
        "policy": policy,
        "scope": scope,
        **counts,
        "bytes_per_direction": 2 * counts["scope_params"],
        "paper_scope_b": paper_scope,
        "paper_personal_b": paper_personal,
        "paper_bytes_per_direction": (
            PAPER_GB[(policy, scope)] * 1e9
            if (policy, scope) in PAPER_GB
            else None
            if paper_scope is None
            else paper_scope * 2e9
        ),
        "note": NOTES.get(policy, ""),
    }


def format_payload(report: dict[str, Any] | list[dict[str, Any]]) -> str:
    """A text table of one report or several, with the paper's numbers beside ours."""
    rows = report if isinstance(report, list) else [report]

    def b(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    # The numpy test backend has no paper row, and its scope is no fraction of a billion.
    sized = [r for r in rows if r["policy"] != "numpy"]
    if not sized:
        return ""
    lines = [
        f"{'policy':8} {'scope':12} {'scope B':>8} {'paper':>6} {'personal B':>10} "
        f"{'paper':>6} {'GB/dir':>7} {'paper':>6}",
        "-" * 72,
    ]
    for r in sized:
        personal = r["personal_params"] / 1e9 if r["personal_params"] else None
        paper_gb = r["paper_bytes_per_direction"]
        lines.append(
            f"{r['policy']:8} {r['scope']:12} {r['scope_params'] / 1e9:8.3f} "
            f"{b(r['paper_scope_b']):>6} {'-' if personal is None else f'{personal:.3f}':>10} "
            f"{b(r['paper_personal_b']):>6} {r['bytes_per_direction'] / 1e9:7.2f} "
            f"{'-' if paper_gb is None else f'{paper_gb / 1e9:.2f}':>6}"
        )
    notes = {r["policy"]: r["note"] for r in rows if r["note"]}
    lines += ["", *(f"{p}: {n}" for p, n in notes.items())]
    return "\n".join(lines)
