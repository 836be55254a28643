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

from pathlib import Path

import numpy as np

from dvla.common.config import ExperimentConfig, LerobotBackendConfig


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
) -> Path:
    """Write the policy with ``scope_values`` (+ a site's personal part) to ``out_dir``."""
    from safetensors.numpy import load_file

    from dvla.client.backends.lerobot_backend import PERSONAL_FILE, build_site_policy
    from dvla.client.backends.lerobot_scopes import merge_lora
    from dvla.client.backends.lerobot_sidecar import copy_sidecar
    from dvla.client.dataset import readable_metadata
    from dvla.client.vlm_bundle import bundle_into_export

    cfg = exp.backend
    if not isinstance(cfg, LerobotBackendConfig):
        raise ValueError(f"export_pretrained needs a lerobot backend, got {cfg.name!r}")
    # The dataset's action feature and statistics, as the sites had them (None: the
    # dataset is not readable here; the pretrained directory's are kept).
    meta = readable_metadata(exp.data.repo_id, exp.data.root)
    policy, _pcfg, pre, post, layout = build_site_policy(cfg, "cpu", meta)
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
    return out_dir
