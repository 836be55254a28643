"""Tiny, real lerobot policies built offline: ``decent-vla make-tiny``, the demo, the tests.

Each tiny policy is the policy's own class built by lerobot's own constructor
(``make_policy``) from a tiny local vision-language model configuration, with input and
output features read from a dataset (two cameras, 8-d state, 7-d action for the synthetic
LIBERO data). Nothing is downloaded: every hub name a policy hard-codes is replaced by a
directory written under ``out_dir``. The result is a standard lerobot pretrained directory
(``config.json`` + ``model.safetensors`` from ``save_pretrained``, and lerobot's
``policy_preprocessor.json`` / ``policy_postprocessor.json`` with the dataset's
normalization statistics) that ``<Policy>.from_pretrained(out_dir)`` and
``make_pre_post_processors(cfg, pretrained_path=out_dir)`` load offline.

Recipe, per policy (the traps are measured facts of lerobot 0.6.1 / transformers 5.5):

- **smolvla**: SmolVLA reads ``vlm_model_name`` through ``AutoConfig``, ``AutoProcessor``
  and ``AutoTokenizer``. ``out_dir/vlm`` holds a tiny ``SmolVLMConfig`` (``config.json``),
  a BPE tokenizer trained here on the dataset's instructions with SmolVLM's special tokens
  (fake image token, image token, global image token, end of utterance, row/col tokens),
  and a ``SmolVLMProcessor``. ``load_vlm_weights=False`` (random VLM) and
  ``resize_imgs_with_padding`` equal to the tiny vision tower's image size. The checkpoint
  stores ``vlm_model_name`` as an absolute path: keep ``out_dir/vlm`` where it is (an
  export of it carries the files and can move: ``dvla.client.vlm_bundle``). See
  ``smolvla.py``.
  Built with ``train_expert_only=False`` and ``freeze_vision_encoder=False``: the paper
  fine-tunes the whole model (Table II counts 0.40 B of 0.45 B). ``smolvla_full.py``
  builds the full-size one the same way (SmolVLM2-500M's published architecture, 450.0 M
  parameters, random weights) for the memory bench ``bench/real_size_round.py``; no
  plugin names it.
- **pi05**: ``get_gemma_config`` knows only ``gemma_300m`` and ``gemma_2b`` and the vision
  tower defaults to full SigLIP, so both size functions are substituted while the model is
  built (8 attention heads kept: ``compute_layer_complete`` assumes them), and the
  pre-processor's hard-coded ``google/paligemma-3b-pt-224`` tokenizer is replaced by a
  local one in ``out_dir/tokenizer``. The sizes are written to a sidecar that every loader
  re-applies (``dvla.client.backends.lerobot_sidecar``). See ``pi05.py``.
- **groot**: a tiny Qwen3-VL directory (config, tokenizer with the vision tokens, image and
  video processors) plus a tiny ``GR00TN17`` checkpoint saved with
  ``load_backbone_weights=False`` becomes ``GrootConfig.base_model_path``; the VLM-encode
  pre-processor step is repointed from ``nvidia/Cosmos-Reason2-2B`` to the local
  directory; ``max_state_dim`` / ``max_action_dim`` are not 32 (GrootConfig silently
  remaps 32 to 132). See ``groot.py``.

Layout: this module dispatches to the builder each policy's plugin names
(``LerobotPolicyPlugin.tiny``; the built-ins' are ``smolvla``, ``pi05``, ``groot``), each
of which imports the shared parts (``parts``) and none of the others. The loading paths
(``backends/``, ``export``) import none of these modules: a tiny checkpoint loads like any
other, its sizes read from the checkpoint itself.
"""

from __future__ import annotations

from pathlib import Path

from dvla.common.plugins import lerobot_policies, resolve


def tiny_policy_names() -> tuple[str, ...]:
    """The installed lerobot policies that name a tiny builder, by name."""
    return tuple(s.name for s in lerobot_policies() if s.tiny is not None)


def build_tiny_policy(policy: str, out_dir: Path, dataset: Path) -> Path:
    """Write a tiny ``policy`` pretrained directory at ``out_dir`` for ``dataset``."""
    builders = {s.name: s.tiny for s in lerobot_policies() if s.tiny is not None}
    if policy not in builders:
        raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(builders)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    built: Path = resolve(builders[policy])(out_dir, Path(dataset))
    return built
