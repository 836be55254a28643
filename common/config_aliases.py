"""The paper's spelling of an experiment (its Fig. 3 file), normalised to ours.

The paper prints a shorter file than ours: ``backend.name`` may name the VLA, LoRA is
set without a scope, and the checkpoint and its input names are left out. Each rule below
only fills a key the file leaves out (or rewrites a value our schema refused before), so a
file that loaded before means what it meant, and an alias file and its canonical twin
resolve to one canonical JSON and one config hash. Nothing is renamed, so every error
still names the key as the user spelled it. docs/reference/aliases.md tables the rules.

Plain dicts in, plain dicts out: this module knows no pydantic model.
"""

from __future__ import annotations

import copy
from typing import Any

from dvla.common.plugins import lerobot_policies, lerobot_policy

# The paper's LIBERO dataset and, per base checkpoint, how its views reach the inputs the
# checkpoint was pretrained on (the maps of configs/paper/*_libero_*.yaml; client/backends/
# lerobot_features.py explains them). Without them lerobot/smolvla_base on LIBERO is
# refused at the site, so a file that names neither checkpoint nor map gets both.
LIBERO_REPO_ID = "HuggingFaceVLA/libero"
LIBERO_INPUTS: dict[str, dict[str, Any]] = {
    "smolvla": {
        "rename_map": {
            "observation.images.image": "observation.images.camera1",
            "observation.images.image2": "observation.images.camera2",
        },
        "empty_cameras": 1,
    },
    "pi05": {
        "rename_map": {
            "observation.images.image": "observation.images.base_0_rgb",
            "observation.images.image2": "observation.images.left_wrist_0_rgb",
        },
        "empty_cameras": 0,
    },
    "groot": {"rename_map": {}, "empty_cameras": 0},
}

DEFAULT_POLICY = "smolvla"


def base_checkpoint(validated: dict[str, Any]) -> str:
    """backend.pretrained left out: the policy's base checkpoint, the paper's starting
    point (Sec. IV-B), as its plugin names it (a pydantic default_factory; ``validated``
    holds the fields validated so far)."""
    # An invalid policy is reported on its own key, a policy without a base checkpoint by
    # LerobotBackendConfig; "" keeps this from adding a second error.
    spec = lerobot_policy(str(validated.get("policy", DEFAULT_POLICY)))
    return (spec.base_checkpoint or "") if spec is not None else ""


def normalize_backend(data: Any) -> Any:
    """LoRA set with no scope federates the adapters (scope: lora). An explicit other
    scope with lora stays an error (LerobotBackendConfig names the valid choice)."""
    if isinstance(data, dict) and data.get("lora") is not None and "scope" not in data:
        return {**data, "scope": "lora"}
    return data


def _backend_name(backend: dict[str, Any]) -> dict[str, Any]:
    # Fig. 3 comments `name: lerobot  # smolvla | pi05 | groot`: a VLA named where the
    # backend goes is the lerobot backend with that policy.
    name = backend.get("name")
    if not isinstance(name, str) or name not in {s.name for s in lerobot_policies()}:
        return backend
    policy = backend.get("policy", name)
    if policy != name:
        raise ValueError(
            f"backend.name {name!r} names the policy, but backend.policy is {policy!r}; "
            f"write name: lerobot with policy: {policy}, or leave policy out"
        )
    return {**backend, "name": "lerobot", "policy": name}


def _libero_inputs(backend: dict[str, Any], data: Any) -> dict[str, Any]:
    # Only when the file leaves the checkpoint to us: a checkpoint the user names keeps
    # the map the user writes (none: the site says which keys are missing).
    if backend.get("name") != "lerobot" or "pretrained" in backend:
        return backend
    repo_id = data.get("repo_id") if isinstance(data, dict) else None
    policy = backend.get("policy", DEFAULT_POLICY)
    if repo_id != LIBERO_REPO_ID or not isinstance(policy, str) or policy not in LIBERO_INPUTS:
        return backend
    return {**copy.deepcopy(LIBERO_INPUTS[policy]), **backend}


def normalize_experiment(data: Any) -> Any:
    """The cross-section rules: the VLA in backend.name, and LIBERO's input map for a base
    checkpoint the file leaves out. Returns a new dict; the caller's is never changed."""
    if not isinstance(data, dict) or not isinstance(data.get("backend"), dict):
        return data
    backend = _libero_inputs(_backend_name(data["backend"]), data.get("data"))
    return {**data, "backend": backend}
