"""What a site fetches from the Hugging Face hub, and one clear error when it cannot.

lerobot, transformers and huggingface_hub each say "cannot fetch" their own way: an
``httpx.ConnectError`` 90 frames deep, ``OfflineModeIsEnabled``, an ``OSError`` "We
couldn't connect to 'https://huggingface.co'" that names no repository, or, for a local
path that does not exist, "Repo id must be in the form 'repo_name' or ...".
``hub_access`` is wrapped around the few places that load a checkpoint, a tokenizer or a
dataset (client/dataset.py, backends/lerobot_build.py) and turns all of them into one
``HubUnavailable`` naming what was fetched, why it failed and what to do. It is a
``ConfigError``: every command and daemon exits 2 on it (1 would make systemd restart a
site that can only fail the same way).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from dvla.common.config import ConfigError

FETCH_HINT = (
    "run `decent-vla fetch EXPERIMENT.yaml` on a machine with internet (same HF_HOME), "
    "then run here with HF_HUB_OFFLINE=1"
)


class HubUnavailable(ConfigError):
    """A checkpoint, tokenizer or dataset that cannot be had here."""

    def __init__(self, what: str, source: str, reason: str, hint: str) -> None:
        self.what, self.source, self.reason, self.hint = what, source, reason, hint
        super().__init__(f"cannot load {what} {source!r}: {reason}; {hint}")


def hub_offline() -> bool:
    from huggingface_hub import constants

    return bool(constants.HF_HUB_OFFLINE)


def looks_like_path(source: str) -> bool:
    """A local path, not a hub id (``org/name``): what the user meant to exist on disk."""
    return (
        source.startswith(("/", ".", "~"))
        or source.count("/") > 1
        or (os.sep != "/" and os.sep in source)
    )


def _chain(err: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    cur: BaseException | None = err
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        yield cur
        cur = cur.__cause__ or cur.__context__


def classify(err: BaseException) -> str | None:
    """offline | unreachable | gated | not-found | bad-path, or None (not a fetch error)."""
    from huggingface_hub import errors as hf

    kinds: list[str] = []
    for e in _chain(err):
        name = type(e).__name__
        if isinstance(e, hf.GatedRepoError):
            return "gated"
        if isinstance(e, hf.OfflineModeIsEnabled):
            kinds.append("offline")
        elif isinstance(e, hf.LocalEntryNotFoundError):
            kinds.append("offline" if hub_offline() else "unreachable")
        elif isinstance(e, hf.RepositoryNotFoundError | hf.RevisionNotFoundError):
            kinds.append("not-found")  # GatedRepoError is one too: checked first
        elif isinstance(e, hf.EntryNotFoundError):  # after its LocalEntryNotFoundError
            kinds.append("not-found")
        elif isinstance(e, hf.HFValidationError):
            kinds.append("bad-path")
        elif name in ("ConnectError", "ConnectTimeout", "ReadTimeout", "gaierror") or (
            isinstance(e, OSError) and "couldn't connect to" in str(e)
        ):
            kinds.append("offline" if hub_offline() else "unreachable")
    for kind in ("not-found", "offline", "unreachable", "bad-path"):
        if kind in kinds:
            return kind
    return None


def explain(
    what: str, source: str, kind: str, set_hint: str, cache: Path | None = None
) -> HubUnavailable:
    from huggingface_hub import constants

    cache = cache or Path(constants.HF_HUB_CACHE)

    if kind == "bad-path" or (looks_like_path(source) and not Path(source).exists()):
        return HubUnavailable(
            what, source, "no such local directory (and not a hub repo id: org/name)", set_hint
        )
    if kind == "offline":
        why = f"not in the hub cache ({cache}) and HF_HUB_OFFLINE is set"
        return HubUnavailable(what, source, why, FETCH_HINT)
    if kind == "unreachable":
        why = f"the hub ({constants.ENDPOINT}) is unreachable and it is not in the cache ({cache})"
        return HubUnavailable(what, source, why, FETCH_HINT)
    if kind == "gated":
        why = "a gated repository: this account has not accepted its terms"
        hint = (
            f"accept them on {constants.ENDPOINT}/{source}, log in (`hf auth login` or "
            "HF_TOKEN), then run `decent-vla fetch EXPERIMENT.yaml`"
        )
        return HubUnavailable(what, source, why, hint)
    why = "no such repository or file on the hub (or it is private)"
    return HubUnavailable(what, source, why, f"check the id, or {set_hint}")


def named_in(err: BaseException, candidates: list[str]) -> list[str]:
    """The candidates an error's chain names (a hub URL holds the repo id), else all."""
    text = " ".join(str(e) for e in _chain(err))
    return [c for c in candidates if c in text] or candidates


@contextlib.contextmanager
def hub_access(
    what: str, source: str | list[str], set_hint: str, cache: Path | None = None
) -> Iterator[None]:
    """Fetch errors inside become one ``HubUnavailable`` about ``what`` ``source``;
    ``set_hint`` says which setting to change (``set backend.pretrained to ...``);
    ``cache``: where it would be cached (default: the hub cache). With several
    ``source`` candidates, the one the error names (all when it names none)."""
    try:
        yield
    except HubUnavailable:
        raise
    except Exception as err:
        kind = classify(err)
        if kind is None:
            raise
        named = source if isinstance(source, str) else " or ".join(named_in(err, source))
        raise explain(what, named, kind, set_hint, cache) from None


def _repo_dir(cache: Path, repo_id: str, repo_type: str) -> Path:
    return cache / f"{repo_type}s--{repo_id.replace('/', '--')}"


def cached_revision(cache: Path, repo_id: str, repo_type: str, prefer: str) -> str | None:
    """The ref of ``repo_id`` in a hub cache: ``prefer``, else the highest ``vX.Y`` tag of
    its major version, else main (None: not cached)."""
    refs = _repo_dir(cache, repo_id, repo_type) / "refs"
    names = sorted(p.name for p in refs.iterdir() if p.is_file()) if refs.is_dir() else []
    if prefer in names:
        return prefer
    major = prefer.split(".")[0] + "."
    tags = [n for n in names if n.startswith(major)]
    if tags:
        return max(tags, key=lambda n: [int(x) for x in n[1:].split(".") if x.isdigit()])
    return "main" if "main" in names else None


def cached_snapshot(cache: Path, repo_id: str, repo_type: str, revision: str) -> Path | None:
    ref = _repo_dir(cache, repo_id, repo_type) / "refs" / revision
    if not ref.is_file():
        return None
    snap = _repo_dir(cache, repo_id, repo_type) / "snapshots" / ref.read_text().strip()
    return snap if snap.is_dir() else None


def lerobot_dataset_cache() -> tuple[Path, str]:
    """(cache, version): where lerobot keeps hub datasets and the format version it reads."""
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
    from lerobot.utils.constants import HF_LEROBOT_HUB_CACHE

    return Path(HF_LEROBOT_HUB_CACHE), CODEBASE_VERSION


def offline_dataset_root(repo_id: str) -> Path | None:
    """The cached snapshot of a hub dataset when the hub is off (else None).

    lerobot 0.6.1 asks the hub for a dataset's version tags before it reads its own cache,
    so with HF_HUB_OFFLINE=1 a dataset ``decent-vla fetch`` downloaded is unreadable by id;
    handed over as the dataset's root, the same snapshot reads offline.
    """
    if not hub_offline() or looks_like_path(repo_id):
        return None
    cache, version = lerobot_dataset_cache()
    rev = cached_revision(cache, repo_id, "dataset", version)
    return None if rev is None else cached_snapshot(cache, repo_id, "dataset", rev)


# The hub repositories a lerobot policy reads besides its checkpoint, and what for. lerobot
# hard-codes them (FACTS.md, "Tiny real policies"): SmolVLA's config names its VLM
# (AutoConfig, AutoProcessor); pi0/pi0.5's processor factory names PaliGemma's tokenizer;
# GR00T N1.7's VLM-encode step names Cosmos-Reason2 (a raw checkpoint's config.json says
# which: groot_raw.backbone_name).
_PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"
_COSMOS_BACKBONE = "nvidia/Cosmos-Reason2-2B"


def backbone_repos(policy: str, checkpoint_config: dict[str, object]) -> list[tuple[str, str]]:
    """(role, repo id) of what ``policy`` loads from the hub besides its checkpoint, given
    the checkpoint's config.json (``{}``: unknown here; lerobot's defaults are named)."""
    if policy == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        vlm = checkpoint_config.get("vlm_model_name") or SmolVLAConfig.vlm_model_name
        weights = bool(checkpoint_config.get("load_vlm_weights", SmolVLAConfig.load_vlm_weights))
        return [("VLM" if weights else "VLM config and processor", str(vlm))]
    if policy in ("pi0", "pi05"):
        return [("tokenizer", _PALIGEMMA_TOKENIZER)]
    if policy == "groot":
        return [("VLM processor", str(checkpoint_config.get("model_name") or _COSMOS_BACKBONE))]
    return []
