"""A tiny ACT built offline by lerobot's own ``ACTConfig`` and ``make_policy``."""

from __future__ import annotations

from pathlib import Path

from dvla.tiny.parts import TINY_CHUNK_SIZE, dataset_meta, make_and_save


def build(out_dir: Path, dataset: Path) -> Path:
    from lerobot.policies.act.configuration_act import ACTConfig

    cfg = ACTConfig(
        # None: torchvision would download ImageNet weights for the ResNet-18 (11 M
        # parameters, the smallest backbone ACT takes; 64 px images keep it fast).
        pretrained_backbone_weights=None,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=8,
        chunk_size=TINY_CHUNK_SIZE,
        n_action_steps=TINY_CHUNK_SIZE,
        device="cpu",
        push_to_hub=False,
    )
    return make_and_save(cfg, dataset_meta(dataset), out_dir)
