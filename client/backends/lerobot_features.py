"""What a site's data must offer a pretrained policy once ``backend.rename_map`` is applied.

The public base checkpoints name their inputs after their pretraining data
(``lerobot/smolvla_base``: ``observation.images.camera1..3``; pi0/pi0.5:
``base_0_rgb``, ``left_wrist_0_rgb``, ``right_wrist_0_rgb``), not after the dataset a
site fine-tunes on (``HuggingFaceVLA/libero``: ``observation.images.image``, ``image2``).
lerobot bridges the names with its own ``RenameObservationsProcessorStep`` (the first
step of every policy pre-processor, ``--rename_map`` in lerobot-train / lerobot-eval) and
pads absent views with ``empty_cameras``; action and state dims come from the dataset
(``make_policy(cfg, ds_meta=...)``) and are zero-padded to the policy's maximum dims.

This module checks, before anything is built or trained, that the renamed data covers
what the policy reads, so that a site with the wrong names is refused with the missing
keys and a suggested ``rename_map`` instead of failing inside the model at step 1.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from dvla.common.config import ConfigError

OBS_IMAGES = "observation.images"
OBS_STATE = "observation.state"
ACTION = "action"
# Views a policy adds for itself with empty_cameras (SmolVLA's and pi0.5's
# validate_features): padded by the model, never expected from the data.
EMPTY_CAMERA_PREFIX = f"{OBS_IMAGES}.empty_camera_"


class FeatureMismatch(ConfigError):
    """The site's data, renamed by backend.rename_map, lacks what the policy reads.

    A ConfigError: dvla-client prints it and exits 2 (not restarted), before training."""


def data_features(meta_features: Mapping[str, Mapping[str, Any]]) -> dict[str, tuple[int, ...]]:
    """Observation and action features of a dataset (LeRobotDatasetMetadata.features)."""
    return {
        k: tuple(int(d) for d in v.get("shape", ()))
        for k, v in meta_features.items()
        if k.startswith("observation.") or k == ACTION
    }


def renamed(features: Mapping[str, Any], rename_map: Mapping[str, str]) -> dict[str, Any]:
    """``features`` as the policy sees them after lerobot's rename step."""
    return {rename_map.get(k, k): v for k, v in features.items()}


def policy_cameras(pcfg: Any) -> list[str]:
    """The camera keys the policy's config reads (its own padded views excluded)."""
    return [k for k in (pcfg.image_features or {}) if not k.startswith(EMPTY_CAMERA_PREFIX)]


def suggest_rename_map(
    data_cameras: list[str], wanted: list[str], rename_map: Mapping[str, str]
) -> dict[str, str]:
    """The given map plus the data's unmatched cameras paired, in order, with the policy's
    missing ones (agent view first, then wrist, as lerobot's LIBERO docs pair them)."""
    out = dict(rename_map)
    have = set(renamed(dict.fromkeys(data_cameras), rename_map))
    missing = [k for k in wanted if k not in have]
    spare = [k for k in data_cameras if k not in rename_map and k not in wanted]
    out.update(zip(spare, missing, strict=False))
    return out


def _camera_allowance(pcfg: Any, empty_cameras: int) -> int | None:
    """How many of the policy's cameras may be absent (None: any but one).

    pi0/pi0.5 pad every configured camera the batch lacks with a masked image (openpi's
    convention); SmolVLA pads at most ``empty_cameras`` of them and silently drops the
    rest, which would train on fewer views than the checkpoint was pretrained with.
    """
    if pcfg.type in ("pi0", "pi05"):
        return None
    return empty_cameras


def _dim_problems(pcfg: Any, feats: Mapping[str, tuple[int, ...]]) -> list[str]:
    problems = []
    for key, limit_name in ((OBS_STATE, "max_state_dim"), (ACTION, "max_action_dim")):
        limit = getattr(pcfg, limit_name, None)
        if key in feats and limit is not None and feats[key] and feats[key][0] > int(limit):
            problems.append(
                f"{key} is {feats[key][0]}-d but the policy pads to {limit_name}={limit}"
            )
    return problems


def check_site_features(
    pcfg: Any,
    meta_features: Mapping[str, Mapping[str, Any]],
    rename_map: Mapping[str, str],
    empty_cameras: int = 0,
    *,
    source: str = "the site's data",
) -> None:
    """Raise FeatureMismatch when ``source``, renamed, cannot feed ``pcfg``'s policy."""
    feats = data_features(meta_features)
    unknown = sorted(k for k in rename_map if k not in feats)
    mapped = renamed(feats, rename_map)
    data_cams = [k for k in feats if k.startswith(f"{OBS_IMAGES}.")]
    have_cams = [k for k in mapped if k.startswith(f"{OBS_IMAGES}.")]
    wanted = policy_cameras(pcfg)
    missing = [k for k in wanted if k not in mapped]
    allowance = _camera_allowance(pcfg, empty_cameras)
    problems = [f"backend.rename_map renames {k!r}, which {source} does not have" for k in unknown]
    if wanted and (
        len(missing) == len(wanted) or (allowance is not None and len(missing) > allowance)
    ):
        pad = "" if allowance is None else f" (backend.empty_cameras pads {allowance})"
        problems.append(f"camera(s) {missing} are missing{pad}")
    if not have_cams:
        problems.append("no camera at all (observation.images.*)")
    needs_state = pcfg.robot_state_feature is not None or pcfg.type == "groot"
    for key in [OBS_STATE] * needs_state + [ACTION]:
        if key not in mapped:
            problems.append(f"{key} is missing")
    problems += _dim_problems(pcfg, mapped)
    if not problems:
        return
    suggestion = suggest_rename_map(data_cams, wanted, rename_map)
    hint = f"suggested backend.rename_map: {json.dumps(suggestion)}"
    still = [k for k in wanted if k not in renamed(dict.fromkeys(data_cams), suggestion)]
    if allowance is not None and len(still) > allowance:
        hint += f" and backend.empty_cameras: {len(still)} (pads {still})"
    raise FeatureMismatch(
        f"{source} cannot feed the {pcfg.type} policy after backend.rename_map "
        f"{json.dumps(dict(rename_map))}: {'; '.join(problems)}. The policy reads cameras "
        f"{wanted}, state {OBS_STATE!r} and {ACTION!r}; the data has {sorted(feats)} "
        f"(cameras after renaming: {have_cams}); {hint}"
    )
