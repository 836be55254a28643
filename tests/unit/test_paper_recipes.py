"""Each paper config states its recipe: what the paper fixes is set, the rest is the
policy's preset, and the file says which knobs it leaves to the preset (paper Sec. IV-B)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

PAPER = sorted((Path(__file__).resolve().parents[2] / "configs" / "paper").glob("*.yaml"))
PRESET_KNOBS = ("batch_size", "lr", "optimizer", "scheduler")


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_config_leaves_the_recipe_to_the_preset_and_says_so(path: Path) -> None:
    text = path.read_text()
    cfg = yaml.safe_load(text)
    assert cfg["fl"]["local_steps"] == 250  # "clients run 250 local steps per round"
    assert not set(PRESET_KNOBS) & set(cfg["backend"])  # the paper leaves them to the preset
    if path.stem.startswith("fig"):
        return  # the paper's own printed file, verbatim: it carries the paper's comments
    comment = " ".join(line.lstrip("# ") for line in text.splitlines() if line.startswith("#"))
    assert "leaves every other knob to the policy's preset" in comment
    for knob in ("batch size", "learning rate", "weight decay", "grad-clip norm"):
        assert knob in comment, knob
