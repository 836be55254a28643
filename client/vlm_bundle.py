"""A policy export that carries its local VLM files and names them by a hub-style id.

SmolVLA reads ``vlm_model_name`` (config.json) and its tokenizer step reads
``tokenizer_name`` (policy_preprocessor.json) through ``AutoConfig`` / ``AutoProcessor`` /
``AutoTokenizer.from_pretrained``. For the tiny VLM (FACTS.md, "Tiny real policies") both
were the absolute path of the build machine's directory, so an export broke as soon as it
moved. What was tried:

- a path relative to the export: transformers resolves it against the process's working
  directory, not the checkpoint's, and lerobot passes it through unchanged, so
  ``lerobot-eval --policy.path=DIR`` run from anywhere else fails;
- rewriting the name at load time in dvla's loader: fixes dvla only, not lerobot's own
  ``from_pretrained`` or ``lerobot-eval``.

What works for every loader: the export holds the files in ``vlm/`` and names them
``dvla-export/<kind>-<content digest>``, a repo id that transformers resolves offline from
the Hugging Face hub cache (``HF_HUB_CACHE``, ``models--dvla-export--.../snapshots/``).
The export registers its ``vlm/`` there; on another machine, dvla's loader and
``decent-vla setup --policy DIR`` register it again from the export's own copy (the id is
a digest of the files, so a registration can never shadow other files).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

BUNDLE_DIR = "vlm"
NAMESPACE = "dvla-export"


def _files(vlm_dir: Path) -> list[Path]:
    return sorted(p for p in vlm_dir.iterdir() if p.is_file())


def bundle_digest(vlm_dir: Path) -> str:
    """SHA-256 over the directory's file names and contents (40 hex: a hub commit id)."""
    h = hashlib.sha256()
    for p in _files(vlm_dir):
        h.update(p.name.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:40]


def repo_id_for(vlm_dir: Path) -> str:
    kind = json.loads((vlm_dir / "config.json").read_text()).get("model_type", "vlm")
    return f"{NAMESPACE}/{kind}-{bundle_digest(vlm_dir)[:16]}"


def hub_cache_dir() -> Path:
    """The hub cache transformers reads: ``$HF_HUB_CACHE`` as set now, else the default."""
    env = os.environ.get("HF_HUB_CACHE")
    if env:
        return Path(env)
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def register(vlm_dir: Path, repo_id: str, cache: Path | None = None) -> Path:
    """Place ``vlm_dir``'s files in the hub cache as ``repo_id`` at revision main.

    The layout is huggingface_hub's (``refs/main`` names the snapshot); plain files instead
    of its blob symlinks, which the offline lookup does not need. Idempotent.
    """
    commit = bundle_digest(vlm_dir)
    repo = (cache or hub_cache_dir()) / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / commit
    if not snapshot.is_dir():
        tmp = repo / "snapshots" / f".{commit}.{os.getpid()}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for p in _files(vlm_dir):
            shutil.copy2(p, tmp / p.name)
        try:
            os.rename(tmp, snapshot)  # whole or absent, for a concurrent reader
        except OSError:  # another process registered it first
            shutil.rmtree(tmp, ignore_errors=True)
    (repo / "refs").mkdir(exist_ok=True)
    ref = repo / "refs" / "main"
    if not ref.is_file() or ref.read_text() != commit:
        ref.write_text(commit)
    return snapshot


def bundle_into_export(policy_config: Any, preprocessor: Any, out_dir: Path) -> str | None:
    """Before ``save_pretrained``: copy a local ``vlm_model_name`` into ``out_dir/vlm`` and
    point the config and the tokenizer step at its repo id (registered here). None when
    the policy names no local VLM directory (a hub id travels as it is)."""
    source = getattr(policy_config, "vlm_model_name", None)
    if not source or not Path(source).is_dir():
        return None
    bundle = Path(out_dir) / BUNDLE_DIR
    bundle.mkdir(parents=True, exist_ok=True)
    for p in _files(Path(source)):
        shutil.copy2(p, bundle / p.name)
    repo_id = repo_id_for(bundle)
    register(bundle, repo_id)
    policy_config.vlm_model_name = repo_id
    for step in getattr(preprocessor, "steps", []):
        if getattr(step, "tokenizer_name", None) == source:
            step.tokenizer_name = repo_id
    return repo_id


def register_bundled(pretrained: str | Path) -> str | None:
    """Register a moved export's ``vlm/`` in this machine's hub cache; its repo id."""
    bundle = Path(pretrained) / BUNDLE_DIR
    config = Path(pretrained) / "config.json"
    if not bundle.is_dir() or not config.is_file():
        return None
    name = json.loads(config.read_text()).get("vlm_model_name", "")
    if not str(name).startswith(f"{NAMESPACE}/"):
        return None
    if name != repo_id_for(bundle):
        raise ValueError(
            f"{bundle} does not hold the files {config} names ({name}); it was altered "
            "after the export: export the policy again"
        )
    register(bundle, name)
    return str(name)
