"""The paper's Fig. 3 file loads as printed and means the paper's SmolVLA experiment; each
alias resolves to the canonical JSON of its twin in our spelling (docs/reference/aliases.md)."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from dvla.common.config import (
    ConfigError,
    experiment_model,
    load_config,
    parse_config,
)

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper"
FIG3 = PAPER / "fig3_smolvla_libero_fl.yaml"

# Fig. 3 of the paper, character for character: the file must stay the figure.
FIG3_TEXT = """\
name: smolvla_libero_fl  # one experiment = one file
backend:                 # policy axis: which VLA
  name: lerobot          #   smolvla | pi05 | groot ...
  lora: {r: 64, alpha: 128}
data:
  repo_id: HuggingFaceVLA/libero
  partitioning:
    scheme: task_round_robin  # deterministic split
    num_clients: 8
fl:
  execution: flower      # local | flower | nvflare
  strategy: {name: fedavg}  # | fedadam | fedprox
  rounds: 100
  local_steps: 250
eval:
  benchmark: {name: libero}
  n_episodes_per_task: 10
"""

SMOLVLA_LIBERO_INPUTS = {
    "rename_map": {
        "observation.images.image": "observation.images.camera1",
        "observation.images.image2": "observation.images.camera2",
    },
    "empty_cameras": 1,
}

# Fig. 3 in our canonical spelling: every key the figure leaves to a default written out.
FIG3_TWIN: dict[str, Any] = {
    "name": "smolvla_libero_fl",
    "backend": {
        "name": "lerobot",
        "policy": "smolvla",
        "pretrained": "lerobot/smolvla_base",
        **SMOLVLA_LIBERO_INPUTS,
        "scope": "lora",
        "lora": {"r": 64, "alpha": 128},
    },
    "data": {
        "repo_id": "HuggingFaceVLA/libero",
        "partitioning": {"scheme": "task_round_robin", "num_clients": 8},
    },
    "fl": {
        "execution": "flower",
        "runtime_mode": "simulation",
        "strategy": {"name": "fedavg"},
        "rounds": 100,
        "local_steps": 250,
    },
    "eval": {"benchmark": {"name": "libero"}, "n_episodes_per_task": 10},
}


def _fig3() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load(FIG3.read_text())
    return data


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("rename_map", "lora"):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_fig3_file_is_the_printed_figure() -> None:
    assert FIG3.read_text() == FIG3_TEXT


def test_fig3_equals_its_canonical_twin() -> None:
    fig3, twin = load_config(FIG3), parse_config(FIG3_TWIN)
    assert fig3.canonical_json() == twin.canonical_json()
    assert fig3.config_hash() == twin.config_hash()
    # The resolved file is a fixed point: loading its dump changes nothing.
    again = experiment_model().model_validate(fig3.model_dump(mode="json"))
    assert again.config_hash() == fig3.config_hash()


def test_fig3_is_the_paper_smolvla_experiment() -> None:
    """Fig. 3 resolves to configs/paper/smolvla_libero_fedavg.yaml except where the figure
    says otherwise (runtime, LoRA, rounds) or leaves the eval schedule out."""
    fig3 = _flat(load_config(FIG3).model_dump(mode="json"))
    ours = _flat(load_config(PAPER / "smolvla_libero_fedavg.yaml").model_dump(mode="json"))
    differ = {k: (ours.get(k), fig3.get(k)) for k in sorted(set(fig3) | set(ours))}
    differ = {k: v for k, v in differ.items() if v[0] != v[1]}
    assert differ == {
        "name": ("smolvla_libero_fedavg", "smolvla_libero_fl"),
        "backend.scope": ("full", "lora"),
        "backend.lora": (None, {"r": 64, "alpha": 128.0, "dropout": 0.0, "target_modules": None}),
        "fl.execution": ("grpc", "flower"),
        "fl.runtime_mode": (None, "simulation"),
        "fl.rounds": (160, 100),
        # The figure sets no eval schedule: no evaluation during the run, and the
        # policy's own replan steps (SmolVLA: 10, as our file states).
        "eval.every_n_rounds": (20, 0),
        "eval.replan_steps": (10, None),
    }


def _with(data: dict[str, Any], section: str, **keys: Any) -> dict[str, Any]:
    data = copy.deepcopy(data)
    data[section] = {**data[section], **keys}
    return data


def _without(data: dict[str, Any], section: str, *keys: str) -> dict[str, Any]:
    data = copy.deepcopy(data)
    for k in keys:
        data[section].pop(k)
    return data


@pytest.mark.parametrize(
    ("alias", "twin"),
    [
        # A VLA named where the backend goes (Fig. 3's comment on backend.name).
        (_with(FIG3_TWIN, "backend", name="smolvla"), FIG3_TWIN),
        (
            _without(_with(FIG3_TWIN, "backend", name="pi05"), "backend", "policy"),
            _with(FIG3_TWIN, "backend", policy="pi05"),
        ),
        # lora with no scope: scope lora.
        (_without(FIG3_TWIN, "backend", "scope"), FIG3_TWIN),
        # No checkpoint on LIBERO: the policy's base checkpoint and its LIBERO map.
        (
            _without(FIG3_TWIN, "backend", "pretrained", "rename_map", "empty_cameras"),
            FIG3_TWIN,
        ),
        (
            _without(
                _with(FIG3_TWIN, "backend", policy="pi05"),
                "backend",
                *("pretrained", "rename_map", "empty_cameras"),
            ),
            _with(
                FIG3_TWIN,
                "backend",
                policy="pi05",
                pretrained="lerobot/pi05_base",
                rename_map={
                    "observation.images.image": "observation.images.base_0_rgb",
                    "observation.images.image2": "observation.images.left_wrist_0_rgb",
                },
                empty_cameras=0,
            ),
        ),
        # No policy: SmolVLA.
        (_without(FIG3_TWIN, "backend", "policy"), FIG3_TWIN),
        # flower and nvflare without a mode: simulation.
        (_without(FIG3_TWIN, "fl", "runtime_mode"), FIG3_TWIN),
        (
            _without(_with(FIG3_TWIN, "fl", execution="nvflare"), "fl", "runtime_mode"),
            _with(FIG3_TWIN, "fl", execution="nvflare", runtime_mode="simulation"),
        ),
    ],
    ids=[
        "name-smolvla",
        "name-pi05",
        "lora-implies-scope",
        "base-checkpoint-and-libero-map",
        "pi05-base-checkpoint-and-libero-map",
        "policy-smolvla",
        "flower-simulation",
        "nvflare-simulation",
    ],
)
def test_alias_resolves_to_its_canonical_twin(alias: dict[str, Any], twin: dict[str, Any]) -> None:
    assert parse_config(alias).canonical_json() == parse_config(twin).canonical_json()


def test_a_checkpoint_the_file_names_keeps_the_files_map() -> None:
    # The LIBERO map comes only with a checkpoint the file leaves to us.
    data = _without(FIG3_TWIN, "backend", "rename_map", "empty_cameras")
    b = parse_config(data).backend
    assert (b.rename_map, b.empty_cameras) == ({}, 0)  # type: ignore[union-attr]


def test_no_libero_map_for_other_data() -> None:
    data = _without(FIG3_TWIN, "backend", "pretrained", "rename_map", "empty_cameras")
    data["data"]["repo_id"] = "my-lab/pick_place"
    b = parse_config(data).backend
    assert b.pretrained == "lerobot/smolvla_base"  # type: ignore[union-attr]
    assert (b.rename_map, b.empty_cameras) == ({}, 0)  # type: ignore[union-attr]


def _error(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        parse_config(data, "fig3.yaml")
    return str(info.value)


def test_lora_with_an_explicit_other_scope_is_still_refused() -> None:
    data = _fig3()
    data["backend"]["scope"] = "full"
    message = _error(data)
    assert "backend: backend.lora is set but backend.scope is 'full'" in message
    assert "federated with scope: lora (or leave scope out: lora implies it)" in message
    assert "to federate scope 'full', drop lora" in message


def test_a_vla_name_and_another_policy_are_refused() -> None:
    data = _fig3()
    data["backend"].update(name="pi05", policy="smolvla")
    message = _error(data)
    assert "backend.name 'pi05' names the policy, but backend.policy is 'smolvla'" in message
    assert "write name: lerobot with policy: smolvla, or leave policy out" in message


def test_errors_name_the_key_as_the_file_spells_it() -> None:
    data = _fig3()
    data["backend"]["lora"]["r"] = 0
    data["backend"]["policy"] = "openvla"
    data["fl"]["execution"] = "ray"
    message = _error(data)
    assert "backend.lora.r: Input should be greater than or equal to 1 (got 0)" in message
    assert "backend.policy: Input should be '" in message
    assert "'groot', 'pi05' or 'smolvla' (got 'openvla')" in message
    assert "fl.execution: Input should be 'flower', 'grpc', 'local' or 'nvflare'" in message
    # No follow-on errors from the defaults computed from a failed key (backend.pretrained,
    # fl.runtime_mode).
    assert "(3 error(s))" in message and "pretrained" not in message
    assert "runtime_mode" not in message


def test_flower_deployment_is_kept() -> None:
    data = _fig3()
    data["fl"]["runtime_mode"] = "deployment"
    assert load_config(FIG3).fl.runtime_mode == "simulation"
    assert parse_config(data).fl.runtime_mode == "deployment"


def test_our_runtimes_dump_no_runtime_mode() -> None:
    # Adding fl.runtime_mode left every local and grpc config's hash as it was.
    for path in sorted(PAPER.glob("*_libero_*.yaml")):
        cfg = load_config(path)
        if cfg.fl.execution in ("local", "grpc"):
            assert cfg.fl.runtime_mode is None
            assert "runtime_mode" not in cfg.canonical_json(), path
