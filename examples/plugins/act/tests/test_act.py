"""ACT through decent-vla: its scopes, its tiny stand-in, and act.yaml federated by real
dvla-server / dvla-client processes, the export loaded by lerobot alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from dvla.common.config import ConfigError, parse_config

pytest.importorskip("lerobot")
EXAMPLE = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _cli(cwd: Path, *args: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    r = subprocess.run(
        [str(BIN / "decent-vla"), *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    logs = "\n".join(p.read_text()[-2000:] for p in cwd.glob("*/logs/*.log"))
    assert r.returncode == 0, r.stderr[-3000:] + logs


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory holding the assets act.yaml names, built by the commands it lists."""
    root = tmp_path_factory.mktemp("act")
    _cli(root, "make-dataset", "act-assets/data", "--episodes-per-task", "2", "--frames", "12")
    _cli(root, "make-tiny", "act", "act-assets/tiny-act", "--dataset", "act-assets/data")
    return root


def _load(path: Path):  # -> ACTPolicy
    from lerobot.policies.act.modeling_act import ACTPolicy

    return ACTPolicy.from_pretrained(str(path))


def test_the_tiny_act_loads_back_with_lerobot(root: Path) -> None:
    from safetensors.torch import load_file

    policy = _load(root / "act-assets" / "tiny-act")
    assert policy.config.pretrained_backbone_weights is None
    saved, state = (
        load_file(root / "act-assets" / "tiny-act" / "model.safetensors"),
        policy.state_dict(),
    )
    assert saved.keys() <= state.keys() and all(saved[k].equal(state[k]) for k in saved)


def test_the_scopes_split_every_trainable_tensor_once(root: Path) -> None:
    from dvla.client.backends.lerobot_policies import scope_config_overrides, spec_for
    from dvla.client.backends.lerobot_scopes import resolve_scope

    policy, spec = _load(root / "act-assets" / "tiny-act"), spec_for("act")
    every = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert every == {n for n, _ in policy.named_parameters()}
    scopes = {s: set(resolve_scope(policy, spec, s).scope) for s in spec.scopes}
    assert scopes["full"] == every and not scopes["action_head"] & scopes["backbone"]
    assert scopes["action_head"] | scopes["backbone"] == every
    assert all(n.startswith("model.backbone.") for n in scopes["backbone"])
    assert "model.action_head.weight" in scopes["action_head"]
    assert scope_config_overrides("act", "full") == {}


def test_lora_and_a_missing_checkpoint_are_refused_by_the_schema() -> None:
    exp = yaml.safe_load((EXAMPLE / "act.yaml").read_text())
    lora = r"the act policy has no scope 'lora' \(it names no LoRA targets\); valid: full, "
    with pytest.raises(ConfigError, match=lora + "action_head, backbone"):
        parse_config({**exp, "backend": {**exp["backend"], "scope": "lora"}})
    with pytest.raises(ConfigError, match=r"backend.pretrained is required: the act policy"):
        parse_config({**exp, "backend": {"name": "lerobot", "policy": "act"}})


@pytest.mark.loopback
def test_act_yaml_federates_and_its_export_loads_with_lerobot(root: Path) -> None:
    from dvla.common.safetensors_flat import read_arrays

    _cli(root, "run", str(EXAMPLE / "act.yaml"), "--out", "run")
    run = root / "run"
    rows = [json.loads(x) for x in (run / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [(r["round"], r["num_sites"]) for r in rows] == [(1, 2), (2, 2)]
    assert all(np.isfinite(r["train_loss"]) for r in rows)
    ckpts = sorted((run / "server" / "checkpoints").glob("round-*"))
    init, master = (read_arrays(c / "master.safetensors") for c in (ckpts[0], ckpts[-1]))
    assert any(not np.array_equal(init[k], master[k]) for k in master)  # it trained
    policy = _load(run / "final_policy")
    assert master.keys() == {n for n, _ in policy.named_parameters()}  # scope full
    state = policy.state_dict()
    for name, value in master.items():
        np.testing.assert_array_equal(state[name].numpy(), value, err_msg=name)
