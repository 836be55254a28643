"""Tiny, real lerobot policies built offline, for tests, the demo and CPU experiments.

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
  export of it carries the files and can move: ``dvla.client.vlm_bundle``).
  Built with ``train_expert_only=False`` and ``freeze_vision_encoder=False``: the paper
  fine-tunes the whole model (Table II counts 0.40 B of 0.45 B).
- **pi05**: ``get_gemma_config`` knows only ``gemma_300m`` and ``gemma_2b`` and the vision
  tower defaults to full SigLIP, so both size functions are substituted while the model is
  built (8 attention heads kept: ``compute_layer_complete`` assumes them), and the
  pre-processor's hard-coded ``google/paligemma-3b-pt-224`` tokenizer is replaced by a
  local one in ``out_dir/tokenizer``. See ``tiny_pi05.py``.
- **groot**: a tiny Qwen3-VL directory (config, tokenizer with the vision tokens, image and
  video processors) plus a tiny ``GR00TN17`` checkpoint saved with
  ``load_backbone_weights=False`` becomes ``GrootConfig.base_model_path``; the VLM-encode
  pre-processor step is repointed from ``nvidia/Cosmos-Reason2-2B`` to the local
  directory; ``max_state_dim`` / ``max_action_dim`` are not 32 (GrootConfig silently
  remaps 32 to 132). See ``tiny_groot.py``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

PolicyName = Literal["smolvla", "pi05", "groot"]
POLICIES: tuple[str, ...] = ("smolvla", "pi05", "groot")

# Tiny VLM sizes: small enough for 0.05 s CPU steps, big enough that every module kind
# of the real architecture exists (several layers, GQA heads, a vision tower).
TINY_IMAGE_SIZE = 64
TINY_CHUNK_SIZE = 10
_SMOLVLM_SPECIAL = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


# ------------------------------------------------------------------------- tokenizer
def _corpus(tasks: Iterable[str]) -> list[str]:
    """Training text: the dataset's instructions plus prompt words the policies add."""
    extra = [
        "Task: ",
        "State: ",
        "Action: ",
        "User:",
        "Assistant:",
        "0 1 2 3 4 5 6 7 8 9",
        "the a an on in of to and pick place put open close turn push",
    ]
    return [*tasks, *extra] * 4


def train_bpe_tokenizer(
    out_dir: Path,
    tasks: Iterable[str],
    *,
    vocab_size: int = 512,
    special: dict[str, str] | None = None,
    bos: str | None = None,
    extra_tokens: Iterable[str] = (),
) -> Any:
    """Train a byte-level BPE tokenizer locally and save it (a transformers fast tokenizer).

    ``special`` maps named special-token attributes (e.g. ``image_token``) to tokens; they
    become attributes with ``*_id`` twins, as in the hub tokenizers they stand in for.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    special = special or {}
    base = ["<|endoftext|>", "<unk>"] + ([bos] if bos else [])
    specials = base + [t for t in [*special.values(), *extra_tokens] if t not in base]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,  # four bars for a sub-second training, drawn on a terminal
    )
    tok.train_from_iterator(_corpus(tasks), trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|endoftext|>",
        pad_token="<|endoftext|>",
        unk_token="<unk>",
        bos_token=bos,
        extra_special_tokens=special or None,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    fast.save_pretrained(out_dir)
    return fast


# ------------------------------------------------------------------------- common
def dataset_meta(dataset: Path):  # -> LeRobotDatasetMetadata
    from dvla.client.dataset import load_metadata

    return load_metadata(str(dataset))


def _task_strings(meta) -> list[str]:
    return [str(t) for t in meta.tasks.index]


def save_pretrained_dir(policy, preprocessor, postprocessor, out_dir: Path) -> Path:
    """What lerobot's training script writes as a checkpoint's pretrained_model folder."""
    policy.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir


def _make_and_save(cfg, meta, out_dir: Path, **processor_kwargs: Any) -> Path:
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from dvla.common.logs import prints_to_log

    torch.manual_seed(0)  # the tiny weights are a function of the recipe only
    with prints_to_log("lerobot"):  # "Reducing the number of VLM layers to 4 ..."
        policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats, **processor_kwargs)
    return save_pretrained_dir(policy, pre, post, out_dir)


# ------------------------------------------------------------------------- smolvla
def write_tiny_smolvlm(vlm_dir: Path, tasks: list[str]) -> Path:
    """A SmolVLM directory (config, tokenizer, processor) that SmolVLA reads offline."""
    from transformers import SmolVLMConfig as _SmolVLMConfig

    config_cls: Any = _SmolVLMConfig  # its generated __init__ signature confuses mypy

    rows_cols = [f"<row_{r}_col_{c}>" for r in range(1, 4) for c in range(1, 4)]
    tok = train_bpe_tokenizer(vlm_dir, tasks, special=_SMOLVLM_SPECIAL, extra_tokens=rows_cols)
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
    vlm_dir = write_tiny_smolvlm(out_dir / "vlm", _task_strings(meta)).resolve()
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
    return _make_and_save(cfg, meta, out_dir)


# ------------------------------------------------------------------------- entry point
def build_tiny_policy(policy: PolicyName, out_dir: Path, dataset: Path) -> Path:
    """Write a tiny ``policy`` pretrained directory at ``out_dir`` for ``dataset``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if policy == "smolvla":
        return build_tiny_smolvla(out_dir, Path(dataset))
    if policy == "pi05":
        from dvla.client.tiny_pi05 import build_tiny_pi05

        return build_tiny_pi05(out_dir, Path(dataset))
    if policy == "groot":
        from dvla.client.tiny_groot import build_tiny_groot

        return build_tiny_groot(out_dir, Path(dataset))
    raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)}")


# ------------------------------------------------------------------------- reloading
# A tiny policy whose sizes lerobot cannot read from its config (pi0.5 hard-codes them in
# code) leaves this file next to config.json; build_context() re-applies those sizes.
TINY_SIDECAR = "dvla_tiny.json"


def build_context(pretrained: str | Path):  # -> contextlib.AbstractContextManager
    """The context a pretrained directory must be (re)built in: a no-op for real models."""
    import contextlib
    import json

    sidecar = Path(pretrained) / TINY_SIDECAR
    if not sidecar.is_file():
        return contextlib.nullcontext()
    spec = json.loads(sidecar.read_text())
    if spec.get("policy") == "pi05":
        from dvla.client.tiny_pi05 import tiny_pi05_sizes

        return tiny_pi05_sizes(spec)
    return contextlib.nullcontext()
