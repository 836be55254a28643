"""`decent-vla fetch EXPERIMENT.yaml`: what an experiment loads from the hub, into the cache.

Compute nodes of a cluster often have no route to the internet. Run on a login node
(same HF_HOME), this downloads every repository a run of the experiment reads: the
policy checkpoint, the backbone or tokenizer the policy loads besides it (lerobot
hard-codes them: client/hub.py ``backbone_repos``) and the dataset. The nodes then run
with HF_HUB_OFFLINE=1. Models go to the hub cache (``HF_HUB_CACHE``); datasets to
lerobot's own snapshot cache (``HF_LEROBOT_HOME/hub``) at the format version lerobot
reads, which is where ``client/dataset.py`` finds them offline.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import structlog

from dvla.client.hub import (
    FETCH_HINT,
    HubUnavailable,
    backbone_repos,
    cached_revision,
    cached_snapshot,
    explain,
    hub_access,
    hub_offline,
    lerobot_dataset_cache,
    looks_like_path,
)
from dvla.common import exitcodes
from dvla.common.config import ExperimentConfig, LerobotBackendConfig, load_config

log = structlog.get_logger("dvla.fetch")

# A backbone read only for its config, processor and tokenizer (the checkpoint holds its
# weights): these files, not gigabytes of safetensors.
CONFIG_FILES = ("*.json", "*.txt", "*.model", "*.jinja", "*.tiktoken")


@dataclass(frozen=True)
class Need:
    """One repository (or local directory) a run of the experiment reads."""

    role: str  # "policy checkpoint", "tokenizer", "dataset", ...
    repo_id: str  # hub id, or the local path
    repo_type: str  # "model" | "dataset" | "local" (not fetched: must exist)
    allow_patterns: tuple[str, ...] | None = None  # None: the whole repository
    local_dir: str | None = None  # a dataset with data.root: downloaded there


def _checkpoint_config(pretrained: str) -> dict[str, object]:
    """The checkpoint's config.json from its directory or the hub cache ({}: neither)."""
    from huggingface_hub import try_to_load_from_cache

    local = Path(pretrained) / "config.json"
    found: object = local if local.is_file() else None
    if found is None and not looks_like_path(pretrained):
        found = try_to_load_from_cache(pretrained, "config.json")
    if not isinstance(found, str | Path):
        return {}
    try:
        doc = json.loads(Path(found).read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _model_need(role: str, source: str, patterns: tuple[str, ...] | None = None) -> Need:
    if Path(source).exists() or looks_like_path(source):
        return Need(role, source, "local")
    return Need(role, source, "model", patterns)


def needs(exp: ExperimentConfig) -> list[Need]:
    """What a run of ``exp`` reads, checkpoint first. A backbone is named from the
    checkpoint's config.json when it is readable here, else from lerobot's defaults."""
    b = exp.backend
    if not isinstance(b, LerobotBackendConfig):
        return []  # the numpy backend reads nothing
    out = [_model_need("policy checkpoint", b.pretrained)]
    for role, repo in backbone_repos(b.policy, _checkpoint_config(b.pretrained)):
        out.append(_model_need(role, repo, None if role == "VLM" else CONFIG_FILES))
    d = exp.data
    if d.repo_id and not exp.eval.only:  # an evaluation-only run trains on nothing
        if d.root is not None:
            out.append(Need("dataset", d.repo_id, "dataset", local_dir=d.root))
        elif Path(d.repo_id).exists() or looks_like_path(d.repo_id):
            out.append(Need("dataset", d.repo_id, "local"))
        else:
            out.append(Need("dataset", d.repo_id, "dataset"))
    return out


@dataclass(frozen=True)
class Fetched:
    need: Need
    path: Path
    size_bytes: int
    state: str  # "downloaded" | "in the cache" | "local" | "missing" (dry run)


def _size(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        if ".cache" in Path(root).relative_to(path).parts:
            continue  # snapshot_download(local_dir=)'s own bookkeeping
        total += sum((Path(root) / f).stat().st_size for f in files)
    return total


def _where(need: Need) -> tuple[Path, str | None, str]:
    """(cache, revision, what to change) of a hub need; revision None: not known yet."""
    from huggingface_hub import constants

    if need.repo_type == "model":
        return Path(constants.HF_HUB_CACHE), "main", "set backend.pretrained to a local directory"
    cache, version = lerobot_dataset_cache()
    return cache, cached_revision(cache, need.repo_id, "dataset", version), "set data.root"


def _dataset_revision(repo_id: str, cached: str | None) -> str:
    """The dataset tag lerobot reads (it asks the hub; offline, the cached one)."""
    from lerobot.datasets.utils import get_safe_version

    _cache, version = lerobot_dataset_cache()
    if hub_offline():
        return cached or version
    return get_safe_version(repo_id, version)


def fetch_one(need: Need, dry_run: bool) -> Fetched:
    if need.repo_type == "local":
        p = Path(need.repo_id).expanduser()
        if not p.exists():
            raise HubUnavailable(
                f"the {need.role}", need.repo_id, "no such local directory", "set the path"
            )
        return Fetched(need, p, _size(p), "local")
    from huggingface_hub import snapshot_download

    cache, revision, hint = _where(need)
    before = cached_snapshot(cache, need.repo_id, need.repo_type, revision) if revision else None
    if need.local_dir is not None:
        local = Path(need.local_dir)
        before = local if (local / "meta" / "info.json").is_file() else None
    if dry_run:
        if before is None:
            return Fetched(need, cache, 0, "missing")
        return Fetched(need, before, _size(before), "in the cache")
    with hub_access(f"the {need.role}", need.repo_id, hint, cache):
        if need.repo_type == "dataset":
            revision = _dataset_revision(need.repo_id, revision)
        log.info("fetch.started", repo_id=need.repo_id, repo_type=need.repo_type, revision=revision)
        path = Path(
            snapshot_download(
                need.repo_id,
                repo_type=need.repo_type,
                revision=revision,
                allow_patterns=list(need.allow_patterns) if need.allow_patterns else None,
                # data.root: lerobot reads a dataset with a root from there, not the cache
                cache_dir=None if need.local_dir else cache,
                local_dir=need.local_dir,
            )
        )
    done = Fetched(need, path, _size(path), "in the cache" if before else "downloaded")
    log.info("fetch.done", repo_id=need.repo_id, state=done.state, size_bytes=done.size_bytes)
    return done


def human_bytes(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n = n / 1000  # type: ignore[assignment]
    raise AssertionError  # unreachable


def format_row(f: Fetched) -> str:
    files = "" if f.need.allow_patterns is None else " (config/tokenizer files)"
    size = human_bytes(f.size_bytes) if f.state != "missing" else "-"
    return (
        f"{f.need.role:<26} {f.need.repo_id:<44} {f.need.repo_type:<8} "
        f"{size:>9}  {f.state}{files}  {f.path}"
    )


def fetch_command(config: str, dry_run: bool) -> int:
    exp = load_config(config)
    wanted = needs(exp)
    if not wanted:
        print(f"{config}: the {exp.backend.name} backend loads nothing from the hub")
        return exitcodes.OK
    failed: list[str] = []
    got: list[Fetched] = []
    for i, need in enumerate(wanted):
        try:
            got.append(fetch_one(need, dry_run))
        except HubUnavailable as err:
            hint = "unset HF_HUB_OFFLINE to download it" if err.hint == FETCH_HINT else err.hint
            failed.append(f"cannot fetch {err.what} {err.source!r}: {err.reason}; {hint}")
            continue
        print(format_row(got[-1]), flush=True)
        if i == 0 and not dry_run:  # the checkpoint's own config names its backbone
            wanted[1:] = needs(exp)[1:]
    for line in failed:
        print(f"decent-vla fetch: {line}", file=sys.stderr)
    if failed:
        return exitcodes.USAGE
    total = human_bytes(sum(f.size_bytes for f in got))
    missing = sum(f.state == "missing" for f in got)
    if dry_run:
        print(f"{len(got) - missing} of {len(got)} here ({total}); {missing} to download")
    else:
        print(
            f"{len(got)} item(s) here, {total} in all; nodes with this HF_HOME can run "
            "with HF_HUB_OFFLINE=1"
        )
    return exitcodes.OK


def preflight(exp: ExperimentConfig) -> None:
    """Refuse a run whose checkpoint or dataset cannot be had here, before anything is
    written or started: a local path that does not exist, or, offline, a hub id not in the
    cache. (The backbone and tokenizer a policy loads besides are the sites' to report:
    a tiny local checkpoint brings its own.)"""
    for need in needs(exp):
        if need.role not in ("policy checkpoint", "dataset"):
            continue
        if need.repo_type != "local" and not hub_offline():
            continue  # the sites download it
        got = fetch_one(need, dry_run=True)  # HubUnavailable for a missing local path
        if got.state == "missing":
            cache, _rev, hint = _where(need)
            raise explain(f"the {need.role}", need.repo_id, "offline", hint, cache)
