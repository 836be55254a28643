"""lerobot's own tools on what dvla produces: a moved export under lerobot-eval, offline.

The export is copied to a new directory and its source (the tiny SmolVLA with its VLM
files) removed; lerobot loads the copy with its own ``from_pretrained`` and scores it
with ``lerobot-eval`` in processes that know nothing of dvla. The second process stands
for another machine: a fresh home (no LIBERO config) and a fresh hub cache, set up with
``decent-vla setup`` only.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.procs import BIN, child_env

pytestmark = [pytest.mark.lerobot, pytest.mark.loopback]

LOAD = """
import sys, torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

path = sys.argv[1]
cfg = PreTrainedConfig.from_pretrained(path)
policy = SmolVLAPolicy.from_pretrained(path)
pre, post = make_pre_post_processors(cfg, pretrained_path=path)
frame = {
    "observation.images.image": torch.rand(3, 64, 64),
    "observation.images.image2": torch.rand(3, 64, 64),
    "observation.state": torch.zeros(8),
    "task": "put the red bowl on the plate",
}
with torch.no_grad():
    action = post(policy.select_action(pre(frame)))
print("action", list(action.shape), bool(torch.isfinite(action).all()))
"""


def _env(home: Path, hub: Path) -> dict[str, str]:
    env = child_env()
    env.pop("LIBERO_CONFIG_PATH", None)  # LIBERO's default (~/.libero) is what is tested
    env.update(HOME=str(home), HF_HUB_CACHE=str(hub), HF_HUB_OFFLINE="1", MUJOCO_GL="egl")
    return env


def _run(argv: list[str], env: dict[str, str], timeout: int) -> subprocess.CompletedProcess:
    r = subprocess.run(
        argv, env=env, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL
    )
    assert r.returncode == 0, f"{argv[:2]}:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


def _moved_export(data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A tiny SmolVLA exported here, copied elsewhere, its sources deleted."""
    from safetensors.numpy import load_file

    from dvla.client.export import export_pretrained
    from dvla.tiny import build_tiny_policy
    from tests.lerobot.helpers import make_exp

    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))  # the export registers here
    tiny = build_tiny_policy("smolvla", tmp_path / "tiny", data)
    weights = load_file(str(tiny / "model.safetensors"))
    export = export_pretrained(make_exp(tiny, data, "smolvla"), weights, tmp_path / "export")
    moved = shutil.copytree(export, tmp_path / "elsewhere" / "policy")
    shutil.rmtree(tiny)
    shutil.rmtree(export)
    for name in ("config.json", "policy_preprocessor.json"):
        assert str(tmp_path) not in (moved / name).read_text(), name  # no build-machine path
    return Path(moved)


def test_a_moved_export_runs_under_lerobots_own_tools(
    eval_assets: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dvla.eval.libero_setup import libero_available

    moved = _moved_export(eval_assets["data"], tmp_path, monkeypatch)
    # Here (the export's hub cache): lerobot's from_pretrained and processors, nothing else.
    r = _run(
        [sys.executable, "-c", LOAD, str(moved)], _env(tmp_path / "home", tmp_path / "hub"), 300
    )
    assert "action [1, 7] True" in r.stdout

    why = libero_available()
    if why is not None:
        pytest.skip(f"LIBERO cannot run here: {why}")
    # "Another machine": no LIBERO config, an empty hub cache; one setup, run twice.
    env = _env(tmp_path / "home2", tmp_path / "hub2")
    setup = [str(BIN / "decent-vla"), "setup", "--policy", str(moved)]
    first = _run(setup, env, 300).stdout
    assert "vlm/ registered as dvla-export/smolvlm-" in first and "(written)" in first
    assert "config.yaml (kept)" in _run(setup, env, 300).stdout
    config = tmp_path / "home2" / ".libero" / "config.yaml"
    assert config.is_file()
    out = tmp_path / "lerobot-eval"
    argv = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={moved}",
        "--policy.device=cpu",
        "--env.type=libero",
        "--env.task=libero_spatial",
        "--env.task_ids=[0]",
        "--env.episode_length=4",  # a smoke run: first reset 20-30 s, then ~0.3 s a step
        "--env.observation_height=128",
        "--env.observation_width=128",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    _run(argv, {**env, "OMP_NUM_THREADS": "1"}, 500)
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1, info["overall"]
