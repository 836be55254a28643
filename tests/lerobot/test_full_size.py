"""The full-size SmolVLA builder is SmolVLA's real architecture (counted on the meta device).

bench/real_size_round.py materialises it (1.8 GB of fp32); here nothing is allocated.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.lerobot


def test_full_size_smolvla_has_the_published_parameter_counts(tmp_path: Path) -> None:
    from dvla.tiny.smolvla_full import count_full_smolvla_meta, meta_tasks, write_full_smolvlm

    vlm = write_full_smolvlm(tmp_path / "vlm", meta_tasks())
    counts = count_full_smolvla_meta(vlm)
    # /work/shared/FACTS.md, from the hub's SmolVLM2-500M config: 450.0 M in all, the
    # action expert 98.2 M. Full fine-tuning leaves SmolVLA's own freezes (the VLM's
    # lm_head, its final norm, the last kept layer's unused parts): 392.9 M trainable.
    assert abs(counts["total"] - 450.0e6) <= 0.1e6, counts
    assert abs(counts["expert"] - 98.2e6) <= 0.1e6, counts
    assert abs(counts["trainable"] - 392.9e6) <= 0.1e6, counts
    # The checkpoint reloads through this directory: its config carries the real sizes.
    text = json.loads((vlm / "config.json").read_text())["text_config"]
    assert (text["hidden_size"], text["num_hidden_layers"], text["vocab_size"]) == (
        960,
        32,
        49280,
    )
