"""What every tiny policy is built from (``dvla.tiny`` has the recipe of each).

Imported by each builder (``smolvla``, ``pi05``, ``groot``), importing none
of them. Loading a checkpoint never comes here: its sizes travel in the checkpoint itself
(``config.json``, or ``dvla.client.backends.lerobot_sidecar``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

# Tiny VLM sizes: small enough for 0.05 s CPU steps, big enough that every module kind
# of the real architecture exists (several layers, GQA heads, a vision tower).
TINY_IMAGE_SIZE = 64
TINY_CHUNK_SIZE = 10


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


# ------------------------------------------------------------------------- dataset
def dataset_meta(dataset: Path):  # -> LeRobotDatasetMetadata
    from dvla.client.dataset import load_metadata

    return load_metadata(str(dataset))


def task_strings(meta) -> list[str]:
    """The dataset's instructions: what the tiny tokenizers are trained on."""
    return [str(t) for t in meta.tasks.index]


# ------------------------------------------------------------------------- saving
def save_pretrained_dir(policy, preprocessor, postprocessor, out_dir: Path) -> Path:
    """What lerobot's training script writes as a checkpoint's pretrained_model folder."""
    policy.save_pretrained(out_dir)
    preprocessor.save_pretrained(out_dir)
    postprocessor.save_pretrained(out_dir)
    return out_dir


def make_and_save(cfg, meta, out_dir: Path, **processor_kwargs: Any) -> Path:
    """lerobot's ``make_policy`` and processors for ``cfg`` and ``meta``, saved at ``out_dir``."""
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from dvla.common.logs import prints_to_log

    torch.manual_seed(0)  # the tiny weights are a function of the recipe only
    with prints_to_log("lerobot"):  # "Reducing the number of VLM layers to 4 ..."
        policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats, **processor_kwargs)
    return save_pretrained_dir(policy, pre, post, out_dir)
