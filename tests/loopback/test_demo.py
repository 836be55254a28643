"""`decent-vla demo` (what `make demo` runs): a real federation of a tiny SmolVLA."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from tests.procs import BIN, child_env

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]


def test_demo_federates_and_exports_a_lerobot_policy(tmp_path: Path) -> None:
    r = subprocess.run(
        [str(BIN / "decent-vla"), "demo"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    for n in (1, 2, 3):
        assert f"round    {n}/3  sites 2  train_loss" in r.stderr
    out = tmp_path / "runs" / "demo"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["rounds_completed"] == 3
    assert summary["bytes_up_wire"] > 0 and summary["final_policy"]

    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from dvla.common.safetensors_flat import read_arrays

    policy = SmolVLAPolicy.from_pretrained(str(out / "final_policy"))
    master = read_arrays(out / "server" / "checkpoints" / "round-000003" / "master.safetensors")
    state = policy.state_dict()
    for name in master:
        # The export holds the final global scope: the server's fp32 master, exactly.
        assert (state[name].float().numpy() == master[name]).all(), name
