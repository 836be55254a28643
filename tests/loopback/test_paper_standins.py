"""The paper configs' path on stand-ins of the real base checkpoints, end to end.

Each stand-in (``tests/standins.py``) names its inputs as the public checkpoint does
(SmolVLA base, pi0.5 base, GR00T N1.7 in NVIDIA's raw layout). It is fine-tuned on
LIBERO-named data through ``decent-vla run`` (one dvla-server, two dvla-clients) with the
scope, rename map and empty cameras of its ``configs/paper/*_libero_fedavg.yaml``; the
exported policy loads with lerobot alone, holds the final master, carries the map in its
pre-processor and is scored in LIBERO, whose env gives the dataset's own keys (1 episode,
4 steps: LIBERO on CPU is slow). This is also each policy's full-scope federation test:
rounds, the FedAvg weights of the partition's shards, a master that moved.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvla.common.config import load_config
from dvla.common.safetensors_flat import read_arrays
from tests.procs import BIN, child_env, run_tiny_federation

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]
PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper"


@pytest.fixture(scope="module")
def libero_data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    pytest.importorskip("lerobot")
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny.parts import dataset_meta, task_strings

    data = make_synthetic_libero(
        tmp_path_factory.mktemp("libero") / "data",
        num_tasks=4,
        episodes_per_task=2,
        frames_per_episode=12,
    )
    return data, task_strings(dataset_meta(data))


@pytest.fixture(scope="module")
def libero_ready() -> None:
    from dvla.eval.libero_setup import libero_available, prepare_libero

    why = libero_available()
    if why is not None:
        pytest.skip(f"LIBERO cannot run here: {why}")
    prepare_libero()


def _paper_backend(policy: str) -> dict[str, Any]:
    """The backend knobs of the policy's FedAvg paper config that concern its inputs."""
    b = load_config(PAPER / f"{policy}_libero_fedavg.yaml").backend
    assert b.name == "lerobot"
    return {
        "scope": b.scope,
        "outside_scope": b.outside_scope,
        "rename_map": dict(b.rename_map),
        "empty_cameras": b.empty_cameras,
    }


def _smoke_eval(policy_dir: Path, out: Path) -> dict[str, Any]:
    argv = [str(BIN / "decent-vla"), "eval", str(policy_dir), "--tasks", "libero_spatial:0"]
    argv += ["--episodes", "1", "--max-steps", "4", "--image-size", "128", "--out", str(out)]
    argv += ["--device", "cpu", "--quiet"]
    env = child_env() | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run(
        argv, capture_output=True, text=True, env=env, timeout=600, stdin=subprocess.DEVNULL
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads((out / "results.json").read_text())


def _rename_step(policy_dir: Path) -> dict[str, Any]:
    pre = json.loads((policy_dir / "policy_preprocessor.json").read_text())
    steps = [s for s in pre["steps"] if s.get("registry_name") == "rename_observations_processor"]
    assert len(steps) == 1, pre["steps"]
    return steps[0]["config"]


@pytest.mark.parametrize("policy", ["smolvla", "pi05", "groot"])
def test_standin_federates_exports_and_scores_in_libero(
    libero_ready, libero_data, tmp_path: Path, policy: str
) -> None:  # type: ignore[no-untyped-def]
    from lerobot.policies.factory import get_policy_class

    from dvla.client.backends.lerobot_sidecar import build_context
    from tests.standins import STANDINS

    data, tasks = libero_data
    standin = STANDINS[policy](tmp_path / "standin", tasks)
    knobs = _paper_backend(policy)
    scope = knobs.pop("scope")
    out = run_tiny_federation(standin, data, tmp_path, policy, scope, knobs)
    rows = [json.loads(x) for x in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2]
    assert all(r["num_sites"] == 2 and np.isfinite(r["train_loss"]) for r in rows)
    # Each site holds episodes out (partitioning.val_fraction): their loss reaches the rows.
    for row in rows:
        assert np.isfinite(row["val_loss"]) and set(row["sites"]) == {"site-0", "site-1"}
        for site in row["sites"].values():
            assert np.isfinite(site["val_loss"])
            assert policy != "smolvla" or np.isfinite(site["val_action_mse"])
    # The sites got their share from the server (decent-vla run gives them no --partition),
    # and each one's FedAvg weight is its shard: its partition entry's train frames.
    part = json.loads((out / "partition.json").read_text())
    frames = {c["site_id"]: c["num_train_frames"] for c in part["clients"]}
    assert all({s: v["weight"] for s, v in r["sites"].items()} == frames for r in rows)
    ckpts = out / "server" / "checkpoints"
    master = read_arrays(ckpts / "round-000002" / "master.safetensors")
    init = read_arrays(ckpts / "round-000000" / "master.safetensors")
    meta = json.loads((ckpts / "round-000002" / "meta.json").read_text())
    assert master.keys() == init.keys() == {t["name"] for t in meta["manifest"]}
    moved = sum(not np.array_equal(master[k], init[k]) for k in master)
    assert moved > len(master) // 2  # the federation trained most of the scope

    final = out / "final_policy"
    # A standard lerobot directory, loaded by lerobot alone, holding the final master.
    with build_context(final):
        loaded = get_policy_class(policy).from_pretrained(str(final))
    state = {k: v.float().numpy() for k, v in loaded.state_dict().items()}
    k = next(n for n in master if n in state)
    np.testing.assert_allclose(state[k], master[k], rtol=0, atol=1e-2)
    config = json.loads((final / "config.json").read_text())
    assert config["type"] == policy
    assert config["output_features"]["action"]["shape"] == [7]  # the dataset's, not the base's
    assert _rename_step(final)["rename_map"] == knobs["rename_map"]
    if policy == "groot":  # a lerobot checkpoint now, built on the raw base it names
        assert not (standin / "policy_preprocessor.json").exists()
        assert Path(config["base_model_path"]) == standin
    else:
        named = {k for k, v in config["input_features"].items() if v["type"] == "VISUAL"}
        assert set(knobs["rename_map"].values()) <= named

    doc = _smoke_eval(final, tmp_path / "eval")
    assert doc["num_episodes"] == 1 and doc["policy_type"] == policy
    (episode,) = doc["episodes"]
    assert episode["steps"] == 4 or episode["success"]


def test_a_site_without_the_map_is_refused_before_training(libero_data, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import yaml

    from tests.standins import build_smolvla_base

    data, tasks = libero_data
    standin = build_smolvla_base(tmp_path / "standin", tasks)
    backend = {"name": "lerobot", "policy": "smolvla", "pretrained": str(standin)}
    cfg = {
        "name": "no-map",
        "backend": {**backend, "device": "cpu", "batch_size": 2},
        "data": {"repo_id": str(data), "partitioning": {"num_clients": 2}},
        "fl": {"rounds": 1, "local_steps": 1},
    }
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "run"
    argv = [str(BIN / "decent-vla"), "run", str(tmp_path / "exp.yaml"), "--out", str(out)]
    r = subprocess.run(argv, capture_output=True, text=True, env=child_env(), timeout=300)
    assert r.returncode == 2, r.stderr  # every site refused: the run's code is theirs
    site = (out / "logs" / "site-0.log").read_text()
    assert "observation.images.camera3" in site and "suggested backend.rename_map" in site
    assert "Traceback" not in site  # a refusal (exit 2), not a crash at step 1
    last = r.stderr.splitlines()[-1]  # the run's one line: the first site to fail, its words
    assert last.startswith("decent-vla run: every site failed; site-"), r.stderr
    assert " exited with code 2: dvla-client: " in last and "camera3" in last, r.stderr
    assert (
        not (out / "server" / "rounds.jsonl").exists()
        or not (out / "server" / "rounds.jsonl").read_text()
    )
