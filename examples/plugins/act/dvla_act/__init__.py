"""lerobot's ACT (Action Chunking Transformer, Zhao et al., RSS 2023) as a decent-vla policy.

The light half: where each scope's tensors live in lerobot 0.6.1's ``ACTPolicy`` and what
builds a tiny stand-in; lerobot builds, loads and trains the policy itself.

    backend: {name: lerobot, policy: act, pretrained: DIR, scope: action_head}
"""

from __future__ import annotations

from dvla.common.plugins import LerobotPolicyPlugin

ACT = LerobotPolicyPlugin(
    "act",
    # The transformer: the CVAE encoder, encoder and decoder with their input projections
    # and position embeddings (model.encoder_*, model.decoder_*), and the action head.
    action_head=("model.vae_encoder", "model.encoder", "model.decoder", "model.action_head."),
    # The vision encoder: torchvision's ResNet up to layer4 (its norms are frozen buffers).
    backbone=("model.backbone.",),
    # No LoRA: ACT's attention is torch's fused nn.MultiheadAttention, whose in-projection
    # is a bare parameter and whose out_proj forward is bypassed, so peft adapters on it
    # would train nothing (scope lora is refused, naming the valid ones).
    base_checkpoint=None,  # ACT is trained per task: backend.pretrained names one
    tiny="dvla_act.tiny:build",
)
