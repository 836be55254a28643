"""Paper Table V's axes from LIBERO-PRO's task files: what changes reaches the policy."""

from __future__ import annotations

from pathlib import Path

import pytest

from dvla.common.config import LIBERO_SUITES
from dvla.eval.robustness import AXES, LANGUAGE_AXES, apply_variant
from dvla.eval.tasks import bddl_language, episode_specs, normalize_instruction

pytestmark = [pytest.mark.lerobot]


def test_every_axis_covers_the_40_tasks(libero_ready) -> None:  # type: ignore[no-untyped-def]
    base = episode_specs({s: None for s in LIBERO_SUITES}, n_episodes=1)
    assert len(base) == 40
    for axis in AXES:
        specs = apply_variant(base, axis)
        for b, v in zip(base, specs, strict=True):
            assert v.variant == axis and (v.suite, v.task_id) == (b.suite, b.task_id)
            assert v.bddl_file and Path(v.bddl_file).is_file()
            assert v.init_states_file and Path(v.init_states_file).is_file()
            assert f"{b.suite}_{AXES[axis]}" in v.bddl_file
        same = [
            normalize_instruction(v.instruction) == normalize_instruction(b.instruction)
            for b, v in zip(base, specs, strict=True)
        ]
        if axis in LANGUAGE_AXES:
            # The trap: the suite's task.language is the file-name instruction, which
            # LIBERO-PRO keeps; the new wording is in the task file.
            assert not any(same), f"{axis}: an instruction was not replaced"
            assert all(v.instruction == bddl_language(v.bddl_file or "") for v in specs)
        else:
            assert all(same), f"{axis} must not change what the policy is told"


def test_object_axis_registers_the_new_categories(libero_ready) -> None:  # type: ignore[no-untyped-def]
    import re

    from libero.libero.envs.base_object import OBJECTS_DICT

    from dvla.eval.robustness import register_appearance_objects

    register_appearance_objects()
    specs = apply_variant(episode_specs({s: None for s in LIBERO_SUITES}, 1), "object")
    used = set()
    for spec in specs:
        text = Path(spec.bddl_file or "").read_text()
        block = re.search(r"\(:objects(.*?)\)", text, re.S)
        used |= {
            line.split(" - ")[1].strip()
            for line in (block.group(1) if block else "").splitlines()
            if " - " in line
        }
    assert used and used <= set(OBJECTS_DICT), sorted(used - set(OBJECTS_DICT))


def test_paraphrase_reaches_the_policy_input(
    libero_ready,
    eval_assets,  # type: ignore[no-untyped-def]
    tmp_path: Path,
) -> None:
    from transformers import AutoTokenizer

    from dvla.eval.command import EvalRequest, run_eval

    seen: list[dict] = []  # type: ignore[type-arg]
    req = EvalRequest(
        target=eval_assets["smolvla"],
        tasks="libero_spatial:0",
        episodes=1,
        max_steps=2,
        image_size=128,
        variant="language",
        out=tmp_path,
        quiet=True,
    )
    doc = run_eval(req, on_batch=seen.append)
    paraphrase = doc["episodes"][0]["instruction"]
    base = episode_specs({"libero_spatial": {0}}, 1)[0].instruction
    assert paraphrase != base and doc["variant"] == "language"
    assert (tmp_path / "robust-language" / "results.json").is_file()
    batch = seen[0]  # what SmolVLA's predict_action_chunk received
    assert [t.strip() for t in batch["task"]] == [paraphrase]
    vlm = Path(doc["policy"]) / "vlm"
    mask = batch["observation.language.attention_mask"][0].bool()
    tokens = batch["observation.language.tokens"][0][mask]
    text = AutoTokenizer.from_pretrained(str(vlm)).decode(tokens.tolist())
    assert paraphrase in text and base not in text


def test_scene_axes_change_what_the_cameras_see(libero_ready) -> None:  # type: ignore[no-untyped-def]
    import numpy as np

    from dvla.eval.envs import LiberoSimulator

    base = episode_specs({"libero_spatial": {0}}, 1, max_steps=1)
    sim = LiberoSimulator(image_size=64)
    try:
        views = {}
        for axis in ("base", "object", "position"):
            obs = sim.open(apply_variant(base, axis)[0])["obs"]
            views[axis] = obs["pixels"]["image"].astype(np.float32)
    finally:
        sim.close()
    for axis in ("object", "position"):
        assert np.abs(views[axis] - views["base"]).mean() > 1.0, axis
