"""Tiny stand-ins for the public base checkpoints, with their feature names and shapes.

The tiny policies of ``decent-vla make-tiny`` (``dvla.tiny``) are built from the
dataset, so their inputs are named as the data names them. The checkpoints the paper
fine-tunes are not (FACTS.md, "Real checkpoints"); these stand-ins carry what each one's
``config.json`` declares, with tiny model sizes, so that the paper configs' rename maps,
empty cameras and padded dims are exercised offline:

- ``lerobot/smolvla_base``: cameras ``observation.images.camera1..3`` (3x256x256), a 6-d
  ``observation.state`` and 6-d ``action`` (SO-100), MEAN_STD state and action, IDENTITY
  images; saved with its base recipe (``train_expert_only``, ``freeze_vision_encoder``).
- ``lerobot/pi05_base``: ``observation.images.base_0_rgb``, ``left_wrist_0_rgb``,
  ``right_wrist_0_rgb`` (3x224x224), state and action at ``max_state_dim`` /
  ``max_action_dim`` (32), QUANTILES state and action (q01/q99).
- ``nvidia/GR00T-N1.7-3B``: NVIDIA's raw layout, not a lerobot checkpoint: a
  ``GR00TN17Config`` ``config.json`` (``model_type: Gr00tN1d7``, no lerobot ``type``),
  sharded safetensors with their index, and Isaac-GR00T's sidecars
  (``processor_config.json``, ``statistics.json``, ``embodiment_id.json``) for a
  pretraining embodiment; LIBERO is a new embodiment to it.

Each checkpoint's normalization statistics are its pretraining data's (made up here, of
the published dims); fine-tuning replaces them with the site dataset's, as lerobot-train
does.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SMOLVLA_CAMERAS = tuple(f"observation.images.camera{i}" for i in (1, 2, 3))
PI05_CAMERAS = tuple(
    f"observation.images.{k}" for k in ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
)
# The pretraining embodiment the GR00T stand-in's sidecars describe (one of N1.7's).
GROOT_PRETRAIN_EMBODIMENT = "gr1"


def _features(cameras: tuple[str, ...], image: int, state: int, action: int):
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image, image)) for k in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state,))
    outputs = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action,))}
    return inputs, outputs


def _pretraining_stats(dims: dict[str, int], seed: int) -> dict[str, dict[str, Any]]:
    """Statistics of a made-up pretraining set of the given dims (all of lerobot's keys)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, Any]] = {}
    for key, dim in dims.items():
        mean = rng.normal(0, 0.5, dim).astype(np.float32)
        std = rng.uniform(0.5, 1.5, dim).astype(np.float32)
        out[key] = {
            "mean": mean,
            "std": std,
            "min": mean - 3 * std,
            "max": mean + 3 * std,
            "q01": mean - 2.3 * std,
            "q99": mean + 2.3 * std,
        }
    return out


def _save(policy, cfg, stats: dict, out_dir: Path, **processor_kwargs: Any) -> Path:
    from lerobot.policies.factory import make_pre_post_processors

    from dvla.tiny.parts import save_pretrained_dir

    pre, post = make_pre_post_processors(cfg, dataset_stats=stats, **processor_kwargs)
    return save_pretrained_dir(policy, pre, post, out_dir)


def build_smolvla_base(out_dir: Path, tasks: list[str]) -> Path:
    """A tiny ``lerobot/smolvla_base``: its inputs, outputs and normalization."""
    import torch
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from dvla.tiny.parts import TINY_IMAGE_SIZE
    from dvla.tiny.smolvla import write_tiny_smolvlm

    vlm = write_tiny_smolvlm(out_dir / "vlm", tasks).resolve()
    inputs, outputs = _features(SMOLVLA_CAMERAS, 256, 6, 6)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm),
        load_vlm_weights=False,
        resize_imgs_with_padding=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        num_vlm_layers=4,
        chunk_size=10,
        n_action_steps=10,
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        push_to_hub=False,
    )
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg)
    stats = _pretraining_stats({"observation.state": 6, "action": 6}, seed=1)
    return _save(policy, cfg, stats, out_dir)


def build_pi05_base(out_dir: Path, tasks: list[str]) -> Path:
    """A tiny ``lerobot/pi05_base``: its cameras, 32-d state/action, QUANTILES."""
    import torch
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from dvla.client.backends.lerobot_sidecar import pi05_sizes
    from dvla.tiny.parts import TINY_IMAGE_SIZE
    from dvla.tiny.pi05 import local_tokenizer, write_tiny_sizes

    spec, tok_dir = write_tiny_sizes(out_dir, tasks)
    inputs, outputs = _features(PI05_CAMERAS, 224, 32, 32)
    cfg = PI05Config(
        chunk_size=10,
        n_action_steps=10,
        image_resolution=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        tokenizer_max_length=64,
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        push_to_hub=False,
    )
    stats = _pretraining_stats({"observation.state": 32, "action": 32}, seed=2)
    torch.manual_seed(0)
    with pi05_sizes(spec), local_tokenizer(tok_dir):
        policy = PI05Policy(cfg)
        return _save(policy, cfg, stats, out_dir)


def _groot_sidecars(base: Path, state_dim: int, action_dim: int, horizon: int) -> None:
    """Isaac-GR00T's processor_config.json, statistics.json and embodiment_id.json."""
    from dvla.tiny.parts import TINY_IMAGE_SIZE

    tag = GROOT_PRETRAIN_EMBODIMENT

    def group(dim: int) -> dict[str, list[float]]:
        return {
            "min": [-1.0] * dim,
            "max": [1.0] * dim,
            "mean": [0.0] * dim,
            "std": [0.5] * dim,
            "q01": [-0.9] * dim,
            "q99": [0.9] * dim,
        }

    modality = {
        "video": {"delta_indices": [0], "modality_keys": ["ego_view"]},
        "state": {"delta_indices": [0], "modality_keys": ["arm"]},
        "action": {"delta_indices": list(range(horizon)), "modality_keys": ["arm"]},
        "language": {"delta_indices": [0], "modality_keys": ["annotation.human.task"]},
    }
    processor = {
        "processor_class": "Gr00tN1d7Processor",
        "processor_kwargs": {
            "modality_configs": {tag: modality},
            "image_target_size": [TINY_IMAGE_SIZE, TINY_IMAGE_SIZE],
            "image_crop_size": [56, 56],
            "use_percentiles": True,
            "max_action_horizon": horizon,
        },
    }
    stats = {tag: {"state": {"arm": group(state_dim)}, "action": {"arm": group(action_dim)}}}
    (base / "processor_config.json").write_text(json.dumps(processor, indent=1))
    (base / "statistics.json").write_text(json.dumps(stats, indent=1))
    (base / "embodiment_id.json").write_text(json.dumps({tag: 1, "new_embodiment": 10}))


def build_groot_n17_raw(out_dir: Path, tasks: list[str]) -> Path:
    """A tiny ``nvidia/GR00T-N1.7-3B`` in NVIDIA's raw layout; returns that directory."""
    import torch
    from lerobot.policies.groot.groot_n1_7 import GR00TN17, GR00TN17Config

    from dvla.tiny.groot import TINY_STATE_ACTION_DIM, write_tiny_gr00t_base
    from dvla.tiny.groot import write_tiny_qwen3_vl as write_vlm

    vlm = write_vlm((out_dir / "vlm").resolve(), tasks)
    scratch = write_tiny_gr00t_base((out_dir / "scratch").resolve(), vlm)
    base = (out_dir / "GR00T-N1.7-tiny").resolve()
    config = GR00TN17Config.from_pretrained(scratch)
    torch.manual_seed(0)
    model = GR00TN17(config, load_backbone_weights=False)
    # NVIDIA publishes shards and an index, never one model.safetensors (which lerobot's
    # GrootPolicy.from_pretrained would take for a fine-tuned lerobot checkpoint).
    model.save_pretrained(base, max_shard_size="2MB")
    if (base / "model.safetensors").exists():
        raise RuntimeError(f"{base}: expected sharded weights; raise the model size")
    _groot_sidecars(base, TINY_STATE_ACTION_DIM, TINY_STATE_ACTION_DIM, config.action_horizon)
    return base


STANDINS = {
    "smolvla": build_smolvla_base,
    "pi05": build_pi05_base,
    "groot": build_groot_n17_raw,
}
