"""Every paper config plans offline: its payload from the full-size architecture."""

from __future__ import annotations

from pathlib import Path

import pytest

from dvla.common.config import load_config
from dvla.experiment.cli import main
from dvla.experiment.plan import format_plan, make_plan

pytestmark = pytest.mark.lerobot
PAPER = sorted((Path(__file__).resolve().parents[2] / "configs" / "paper").glob("*.yaml"))

# (scope params, personal params) in billions, to 2 decimals: paper Tables II and III,
# with the documented differences (pi0.5's unused LM heads and SmolVLA's frozen last
# VLM layer are never sent, so they count neither as scope nor as personal).
EXPECTED = {
    "pi05_libero_fedavg": (3.35, 0.0),
    "pi05_libero_centralized": (3.35, 0.0),
    "pi05_libero_fedadam": (3.35, 0.0),
    "pi05_libero_fedprox": (3.35, 0.0),
    "pi05_libero_lora": (0.12, 0.0),
    "pi05_libero_personal_action_head": (0.43, 2.92),
    "pi05_libero_personal_backbone": (2.92, 0.43),
    # The real-robot study (Sec. Q5): pi0.5 fully fine-tuned on SO-101 sites' data.
    "pi05_so101_2site_fedavg": (3.35, 0.0),
    "pi05_so101_2site_centralized": (3.35, 0.0),
    "pi05_so101_3site_fedavg": (3.35, 0.0),
    "pi05_so101_3site_centralized": (3.35, 0.0),
    "groot_libero_fedavg": (1.62, 0.0),
    "groot_libero_centralized": (1.62, 0.0),
    "groot_libero_lora": (0.39, 0.0),
    "groot_libero_personal_action_head": (1.62, 1.52),
    "groot_libero_personal_backbone": (1.52, 1.62),
    "smolvla_libero_fedavg": (0.39, 0.0),
    "smolvla_libero_centralized": (0.39, 0.0),
    "smolvla_libero_lora": (0.04, 0.0),
    "smolvla_libero_personal_action_head": (0.10, 0.29),
    "smolvla_libero_personal_backbone": (0.29, 0.10),
    # Paper Fig. 3, verbatim: SmolVLA with LoRA r=64 (the adapters of smolvla_libero_lora).
    "fig3_smolvla_libero_fl": (0.04, 0.0),
}


def test_every_paper_config_has_an_expectation() -> None:
    assert {p.stem for p in PAPER} == set(EXPECTED)


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_config_dry_run_plan(path: Path) -> None:
    exp = load_config(path)
    plan = make_plan(exp, dataset_optional=True)
    scope_b, personal_b = EXPECTED[path.stem]
    assert round(plan.scope_params / 1e9, 2) == scope_b
    assert round(plan.personal_params / 1e9, 2) == personal_b
    assert plan.payload_bytes == 2 * plan.scope_params
    text = format_plan(plan)
    assert f"{exp.num_clients} site(s)" in text and "bf16 per direction" in text
    renames = ", ".join(f"{k} -> {v}" for k, v in exp.backend.rename_map.items()) or "none"
    assert f"inputs       rename_map: {renames}; empty_cameras: {exp.backend.empty_cameras}" in text


def test_fig3_file_plans_from_the_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    """`decent-vla run configs/paper/fig3_smolvla_libero_fl.yaml --dry-run`, the file as the
    paper prints it: planned without Flower, which only running it needs."""
    path = next(p for p in PAPER if p.stem == "fig3_smolvla_libero_fl")
    assert main(["run", str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("experiment   smolvla_libero_fl")
    assert "Reducing the number of VLM layers" not in out  # lerobot's print: the tool log's
    assert "policy       lerobot/smolvla (lerobot/smolvla_base, scope lora)" in out
    assert (
        "execution    flower (simulation): 8 site(s), 100 rounds x 250 local steps, strategy fedavg"
    ) in out
    assert (
        "inputs       rename_map: observation.images.image -> observation.images.camera1, "
        "observation.images.image2 -> observation.images.camera2; empty_cameras: 1"
    ) in out
