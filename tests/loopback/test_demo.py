"""`decent-vla demo` (what `make demo` runs): a real federation of a tiny SmolVLA."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from dvla.common.logs import read_json_events
from tests.procs import BIN, child_env

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]

# What the libraries put on a first run's terminal before their output was routed to
# the logs: torchcodec's loader tracebacks (lerobot's PyAV fallback), one HF datasets
# `Map:` bar per saved episode, peft's FutureWarning, tokenizers' training bars,
# lerobot's prints.
NOISE = (
    "Traceback",
    "Map:",
    "FutureWarning",
    "torchcodec",
    "Pre-processing sequences",
    "Loading weights",
    "Reducing the number of VLM layers",
)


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
    _assert_one_clean_screen(r.stdout + r.stderr, out / "logs")

    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    from dvla.common.safetensors_flat import read_arrays

    policy = SmolVLAPolicy.from_pretrained(str(out / "final_policy"))
    master = read_arrays(out / "server" / "checkpoints" / "round-000003" / "master.safetensors")
    state = policy.state_dict()
    for name in master:
        # The export holds the final global scope: the server's fp32 master, exactly.
        assert (state[name].float().numpy() == master[name]).all(), name


def _assert_one_clean_screen(screen: str, logs: Path) -> None:
    """What is built (with its time), the rounds, where the result is; nothing else."""
    for noise in NOISE:
        assert noise not in screen, f"{noise!r} on the terminal:\n{screen[-3000:]}"
    assert "building the synthetic LIBERO-like dataset" in screen
    assert "building a tiny SmolVLA" in screen and "done in" in screen
    assert "final global policy: runs/demo/final_policy" in screen
    assert f"logs in {Path('runs') / 'demo' / 'logs'}" in screen
    # The logs keep what the terminal no longer shows, at its level, as JSON events:
    # the tool's (it built the dataset and exported the policy) and each site's.
    tool = read_json_events(logs / "decent-vla.log")
    fallback = [e for e in tool if e["event"] == "dataset.video_backend"]
    assert fallback and fallback[0]["level"] == "info", tool[:5]
    if fallback[0]["backend"] == "pyav":  # no FFmpeg here: the libraries that were missing
        assert "torchcodec" in fallback[0]["reason"]
    warned = [e for e in tool if e.get("logger") == "py.warnings"]
    assert all(e["level"] == "warning" and e["category"] for e in warned), warned
    assert any(e.get("logger") == "lerobot" for e in tool)  # its prints, as info events
    site = read_json_events(logs / "site-0.log")
    assert any(e["event"] == "dataset.video_backend" for e in site)
