"""Payload of the full-size architectures (meta device) against the paper's Tables II/III."""

from __future__ import annotations

import pytest

from dvla.experiment.payload import PAPER, PAPER_GB, format_payload, payload_report, scope_report
from tests.lerobot.helpers import make_exp

pytestmark = pytest.mark.lerobot

# Tensors the paper counts and dvla never sends (payload.NOTES says why), in parameters.
PI05_EXPERT_LM_HEAD = 257_152 * 1024  # untied, unused: dvla freezes it
# SmolVLA's frozen last kept VLM layer (q, k, v, o, MLP, 2 norms) and final text norm.
SMOLVLA_FROZEN_LAYER = (2 * 960 * 960 + 2 * 960 * 320 + 3 * 960 * 2560 + 2 * 960) + 960
PAPER_ALSO_COUNTS = {
    ("pi05", "full"): (PI05_EXPERT_LM_HEAD, 0),
    ("pi05", "action_head"): (PI05_EXPERT_LM_HEAD, 0),
    ("pi05", "backbone"): (0, PI05_EXPERT_LM_HEAD),
    ("smolvla", "full"): (SMOLVLA_FROZEN_LAYER, 0),
    ("smolvla", "backbone"): (SMOLVLA_FROZEN_LAYER, 0),
    ("smolvla", "action_head"): (0, SMOLVLA_FROZEN_LAYER),
}
TOTALS = {"smolvla": 450_046_176, "pi05": 4_143_404_816, "groot": 3_144_016_000}


@pytest.fixture(scope="module")
def reports() -> dict[tuple[str, str], dict]:
    return {(p, s): scope_report(p, s) for p, s in PAPER}


@pytest.mark.parametrize("key", sorted(PAPER))
def test_counts_match_the_paper(reports, key):
    r = reports[key]
    paper_scope, paper_personal = PAPER[key]
    extra_scope, extra_personal = PAPER_ALSO_COUNTS.get(key, (0, 0))
    assert r["base_params"] == TOTALS[key[0]]  # the real architecture, all of it
    assert round((r["scope_params"] + extra_scope) / 1e9, 2) == paper_scope
    if paper_personal is not None:
        assert round((r["personal_params"] + extra_personal) / 1e9, 2) == paper_personal
    else:
        assert r["personal_params"] == 0
    assert r["bytes_per_direction"] == 2 * r["scope_params"]
    if key in PAPER_GB:
        # 0.01 GB: the paper's 7.24 GB is 2 x its rounded 3.62 B (2 x 3.6168 B = 7.23 GB).
        assert abs(2 * (r["scope_params"] + extra_scope) / 1e9 - PAPER_GB[key]) <= 0.0101
    if extra_scope or extra_personal:
        assert r["note"], "a difference from the paper must be explained in the report"


def test_partial_scopes_split_the_model(reports):
    for policy in ("smolvla", "pi05", "groot"):
        head, backbone = reports[(policy, "action_head")], reports[(policy, "backbone")]
        assert head["scope_params"] == backbone["personal_params"]
        assert backbone["scope_params"] == head["personal_params"]


def test_report_from_an_experiment_and_table(tmp_path):
    exp = make_exp(tmp_path, tmp_path, "smolvla", "lora")
    r = payload_report(exp)
    assert (r["policy"], r["scope"]) == ("smolvla", "lora")
    assert round(r["scope_params"] / 1e9, 2) == 0.04
    up, down = r["directions"]  # the default codecs: bf16 both ways
    assert up.nbytes == down.nbytes == r["bytes_per_direction"] == 2 * r["scope_params"]
    text = format_payload(r)
    assert "smolvla" in text and "lora" in text and "0.04" in text
