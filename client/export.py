"""Export a federated result as a standard lerobot pretrained policy directory.

The policy is rebuilt from ``exp.backend.pretrained`` exactly as a site builds it (same
scope, same adapters), the global scope (and optionally one site's personal part) is loaded
into it, LoRA adapters are merged into their base weights, and lerobot's own
``save_pretrained`` writes the policy and its pre/post-processors. The result loads with
``<Policy>.from_pretrained(out_dir)`` and ``make_pre_post_processors(cfg,
pretrained_path=out_dir)``, with no dvla code involved (tiny pi0.5 aside: its sizes live
in code, see ``dvla.client.backends.lerobot_sidecar``). A tiny SmolVLA's local VLM files are
copied into ``out_dir/vlm`` and named by a repo id in the offline hub cache, so the export
can move (``dvla.client.vlm_bundle``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvla.common.config import ExperimentConfig, LerobotBackendConfig

README_FILE = "README.md"


class ExportError(ValueError):
    """An export that would not be the sites' policy; the message says what is missing."""


@dataclass
class StatsMeta:
    """What ``make_policy(cfg, ds_meta=...)`` and the processors read of a dataset, built
    from the sites' statistics where no dataset is readable: the features (dtype, shape,
    names) the sites declared and the normalizer they trained with."""

    features: dict[str, dict[str, Any]]
    stats: dict[str, dict[str, np.ndarray]]
    root: str  # what messages name it by
    fps: int = 30
    camera_keys: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class NormalizerSource:
    """Where an export's features and statistics come from, and how the README says it."""

    meta: Any  # a LeRobotDatasetMetadata or a StatsMeta
    text: str


def _stats_meta(summaries: dict, stats: dict, label: str) -> StatsMeta:
    features = {
        k: {"dtype": v.dtype, "shape": list(v.shape), "names": v.names}
        for k, v in sorted(summaries.items())
    }
    cams = [k for k, v in features.items() if v["dtype"] in ("image", "video")]
    return StatsMeta(features, stats, label, camera_keys=cams)


def _run_pool(run_stats: Path) -> tuple[dict, int] | None:
    """The run's pooled summaries (the server's pooled.stats), or the merge of the sites'
    own where the server pooled none (a split dataset); with the number of sites."""
    from dvla.common import featstats

    pooled = run_stats / "pooled.stats"
    sites = sorted((run_stats / "sites").glob("*.stats")) if run_stats.is_dir() else []
    if pooled.exists():
        return featstats.decode(pooled.read_bytes()), len(sites)
    if sites:
        return featstats.merge([featstats.decode(p.read_bytes()) for p in sites]), len(sites)
    return None


def normalizer_source(
    exp: ExperimentConfig, personal_dir: Path | None = None, run_stats: Path | None = None
) -> NormalizerSource:
    """The features and normalizer statistics of the policy to export, never silently
    the checkpoint's: a site's own (data.normalization per_site, its personalized
    export), else the dataset when the sites share one and it is readable here, else the
    statistics the sites sent the server; ExportError when none of these is at hand."""
    from dvla.client.backends.lerobot_backend import NORMALIZER_FILE, PERSONAL_META
    from dvla.client.dataset import readable_metadata
    from dvla.common import featstats, normalizer

    site_owned = exp.data.partitioning.scheme == "site_owned"
    own = None if personal_dir is None else Path(personal_dir) / NORMALIZER_FILE
    if exp.data.normalization == "per_site" and own is not None and own.exists():
        site = json.loads((own.parent / PERSONAL_META).read_text()).get("site_id", "?")
        site_file = None if run_stats is None else run_stats / "sites" / f"{site}.stats"
        stats = normalizer.decode(own.read_bytes())
        if site_file is not None and site_file.exists():
            summaries = featstats.decode(site_file.read_bytes())
            return NormalizerSource(
                _stats_meta(summaries, stats, f"site {site}'s statistics"),
                f"site {site}'s own statistics (data.normalization per_site), as it trained",
            )
    if not site_owned:
        meta = readable_metadata(exp.data.repo_id, exp.data.root)
        if meta is not None:
            return NormalizerSource(meta, f"the dataset's own statistics ({exp.data.repo_id})")
    pool = None if run_stats is None else _run_pool(Path(run_stats))
    if pool is not None:
        summaries, sites = pool
        what = "pooled" if site_owned else "merged"
        return NormalizerSource(
            _stats_meta(summaries, featstats.to_lerobot(summaries), f"the {sites} sites' pool"),
            f"the statistics of {sites} sites, {what} at the server from what each sent "
            "(exact mean, std, min and max; quantiles within the KLL sketches' rank error "
            f"of {featstats.quantile_rank_error():.4f})"
            + (
                "; the sites normalized with their own (per_site): this is the global "
                "policy's, for data like the union of theirs"
                if exp.data.normalization == "per_site"
                else ""
            ),
        )
    where = "the sites own their data" if site_owned else f"{exp.data.repo_id} is not readable"
    raise ExportError(
        f"the export needs the sites' features and normalization statistics, and {where} "
        f"here and no run statistics were given ({run_stats or 'none'}: RUN/server/stats); "
        f"without them it would carry {exp.backend.pretrained}'s features and statistics, "
        "which are not the sites' (another action space, the pretraining action.mean). "
        "Export from the run directory (its server/stats), or make the dataset readable "
        "(data.repo_id / data.root)"
    )


def _load_values(params: dict, values: dict[str, np.ndarray], what: str) -> None:
    import torch

    missing = [n for n in params if n not in values]
    if missing:
        raise KeyError(
            f"the {what} lacks {len(missing)} of its {len(params)} tensors, first {missing[0]!r}"
        )
    with torch.no_grad():
        for name, param in params.items():
            value = np.asarray(values[name])
            if tuple(value.shape) != tuple(param.shape):
                raise ValueError(
                    f"{what} tensor {name!r} has shape {list(value.shape)}, the "
                    f"policy's is {list(param.shape)}"
                )
            param.copy_(torch.from_numpy(np.ascontiguousarray(value, np.float32)))


def export_pretrained(
    exp: ExperimentConfig,
    scope_values: dict[str, np.ndarray],
    out_dir: Path,
    personal_dir: Path | None = None,
    run_stats: Path | None = None,
) -> Path:
    """Write the policy with ``scope_values`` (+ a site's personal part) to ``out_dir``,
    with the sites' features and normalizer (``normalizer_source``; ``run_stats`` is the
    run's RUN/server/stats)."""
    from safetensors.numpy import load_file

    from dvla.client.backends.lerobot_backend import PERSONAL_FILE, build_site_policy
    from dvla.client.backends.lerobot_scopes import merge_lora
    from dvla.client.backends.lerobot_sidecar import copy_sidecar
    from dvla.client.vlm_bundle import bundle_into_export

    cfg = exp.backend
    if not isinstance(cfg, LerobotBackendConfig):
        raise ValueError(f"export_pretrained needs a lerobot backend, got {cfg.name!r}")
    # The action feature and statistics the sites had; refused rather than the
    # checkpoint's when there is no source of them here.
    source = normalizer_source(exp, personal_dir, run_stats)
    policy, _pcfg, pre, post, layout = build_site_policy(cfg, "cpu", source.meta)
    _load_values(layout.scope, scope_values, "global scope")
    if layout.personal:
        if personal_dir is None:
            import logging

            logging.getLogger(__name__).warning(
                "export.personal_missing: scope %s leaves %d tensors personal; they keep "
                "their pretrained values",
                cfg.scope,
                len(layout.personal),
            )
        else:
            _load_values(
                layout.personal, load_file(str(Path(personal_dir) / PERSONAL_FILE)), "personal part"
            )
    if cfg.scope == "lora":
        merge_lora(policy)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # A local VLM directory travels with the export (vlm/), named by a hub-style id; the
    # source's path on this machine (lerobot's provenance field) means nothing elsewhere,
    # and lerobot sets it from --policy.path when it loads the export.
    bundle_into_export(policy.config, pre, out_dir)
    policy.config.pretrained_path = None
    policy.save_pretrained(out_dir)
    pre.save_pretrained(out_dir)
    post.save_pretrained(out_dir)
    copy_sidecar(cfg.pretrained, out_dir)
    _write_readme(out_dir, exp, policy, source, personal_dir)
    return out_dir


def _write_readme(
    out_dir: Path, exp: ExperimentConfig, policy: Any, source: NormalizerSource, personal: Any
) -> None:
    cfg = policy.config
    feats = [
        f"- `{k}`: {getattr(v, 'type', '')!s} {list(getattr(v, 'shape', ()))}"
        for k, v in [*cfg.input_features.items(), *cfg.output_features.items()]
    ]
    renames = ", ".join(f"`{k}` -> `{v}`" for k, v in exp.backend.rename_map.items()) or "none"
    text = "\n".join(
        [
            f"# {exp.name}: {'a site' if personal else 'the global'}'s policy, exported by dvla",
            "",
            f"Policy: lerobot `{cfg.type}` from `{exp.backend.pretrained}`, scope "
            f"`{exp.backend.scope}`. Load it with `--policy.path={out_dir.name}` or "
            "`from_pretrained`.",
            "",
            f"Normalization: {source.text}.",
            "",
            "Features (the policy's, after the rename map):",
            *feats,
            "",
            f"Rename map (dataset key -> policy key, carried in the preprocessor): {renames}.",
            "",
        ]
    )
    (out_dir / README_FILE).write_text(text)
