"""Site-owned SO-101 data: each site's statistics, the normalizer it trains with, and an
export that carries the sites' own action space and statistics, never the checkpoint's
(issue 27). The export is loaded the way ``lerobot-rollout`` loads a policy for the arm."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dvla.client.backends import SiteData, build_backend
from dvla.client.so101 import JOINT_NAMES
from dvla.common import featstats, normalizer
from dvla.common.config import parse_config

pytestmark = pytest.mark.lerobot
SITES = ("site-a", "site-b")


@pytest.fixture
def so101(so101_two_sites: dict[str, Path]) -> dict[str, Path]:
    return so101_two_sites


def _exp(so101: dict[str, Path], normalization: str):  # -> ExperimentConfig
    return parse_config(
        {
            "name": "so101-test",
            "backend": {
                "name": "lerobot",
                "policy": "pi05",
                "pretrained": str(so101["policy"]),
                "batch_size": 2,
                "device": "cpu",
            },
            "data": {
                "site_sources": {s: str(so101[s]) for s in SITES},
                "features": {"observation.state": [6], "action": [6]},
                "normalization": normalization,
                "partitioning": {"scheme": "site_owned", "num_clients": 2},
            },
            "fl": {"sites": list(SITES), "rounds": 1, "local_steps": 1},
        }
    )


def _column(path: Path, key: str) -> np.ndarray:
    import pyarrow.parquet as pq

    tables = [pq.read_table(p, columns=[key]) for p in sorted(path.glob("data/**/*.parquet"))]
    return np.concatenate([np.stack(t.column(key).to_pylist()) for t in tables])


def _normalizer_file(export: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    (path,) = export.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    return load_file(str(path))


def test_per_site_trains_with_its_own_shard_and_exports_it(
    so101: dict[str, Path], tmp_path: Path
) -> None:
    from dvla.client.export import export_pretrained

    exp = _exp(so101, "per_site")
    backend = build_backend(
        exp, site_id="site-b", data=SiteData(source=str(so101["site-b"])), state_dir=tmp_path / "b"
    )
    sent = featstats.decode(backend.feature_stats())
    action = _column(so101["site-b"], "action")
    np.testing.assert_allclose(sent["action"].mean, action.mean(0), rtol=1e-6, atol=1e-6)
    assert sent["action"].names == list(JOINT_NAMES)
    assert {"observation.images.overhead", "observation.images.wrist"} <= set(sent)
    # The preprocessor normalizes with this shard's statistics, not the dataset file's.
    (norm,) = [s for s in backend.preprocessor.steps if type(s).__name__.startswith("Normalizer")]
    own = featstats.to_lerobot(sent)
    np.testing.assert_array_equal(norm.stats["action"]["q99"], own["action"]["q99"])
    assert backend.normalizer_source == "own shard"
    backend.save_personal(tmp_path / "b" / "personal")
    kept = normalizer.decode((tmp_path / "b" / "personal" / "normalizer.json").read_bytes())
    np.testing.assert_array_equal(kept["action"]["mean"], own["action"]["mean"])
    # Its personalized export carries that normalizer and the site's features.
    stats = tmp_path / "run-stats"
    (stats / "sites").mkdir(parents=True)
    (stats / "sites" / "site-b.stats").write_bytes(backend.feature_stats())
    out = export_pretrained(
        exp, backend.get_scope(), tmp_path / "export", tmp_path / "b" / "personal", stats
    )
    saved = _normalizer_file(out)
    np.testing.assert_array_equal(saved["action.mean"], own["action"]["mean"])
    assert "site site-b's own statistics" in (out / "README.md").read_text()


def test_the_export_refuses_to_fall_back_to_the_checkpoints_statistics(
    so101: dict[str, Path], tmp_path: Path
) -> None:
    from dvla.client.export import ExportError, export_pretrained

    exp = _exp(so101, "pooled")
    with pytest.raises(ExportError) as e:
        export_pretrained(exp, {}, tmp_path / "export", run_stats=tmp_path / "no-stats")
    assert "the sites own their data" in str(e.value)
    assert "Export from the run directory (its server/stats)" in str(e.value)
    assert not (tmp_path / "export").exists()  # nothing half-written


def test_a_pooled_export_runs_an_so101_observation_as_lerobot_rollout_does(
    so101: dict[str, Path], tmp_path: Path
) -> None:
    import torch
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.policies.utils import make_robot_action, prepare_observation_for_inference

    from dvla.client.backends.lerobot_sidecar import build_context
    from dvla.client.export import export_pretrained
    from dvla.server.feature_stats import FeatureStatsStore

    exp = _exp(so101, "pooled")
    store = FeatureStatsStore(tmp_path / "stats")
    scope = None
    for sid in SITES:
        b = build_backend(
            exp, site_id=sid, data=SiteData(source=str(so101[sid])), state_dir=tmp_path / sid
        )
        store.put(sid, b.feature_stats())
        scope = b.get_scope()
    pooled = normalizer.decode(store.pool(list(SITES)))
    assert scope is not None
    out = export_pretrained(exp, scope, tmp_path / "export", run_stats=tmp_path / "stats")
    assert "the statistics of 2 sites, pooled at the server" in (out / "README.md").read_text()
    saved = _normalizer_file(out)
    for stat in ("mean", "std", "q01", "q99"):
        np.testing.assert_array_equal(saved[f"action.{stat}"], pooled["action"][stat])
    # Both sites' frames: wrist_roll's pooled mean sits between the two calibrations.
    both = np.concatenate([_column(so101[s], "action") for s in SITES])
    np.testing.assert_allclose(pooled["action"]["mean"], both.mean(0), rtol=1e-5, atol=1e-4)
    config = json.loads((out / "config.json").read_text())
    assert config["output_features"]["action"]["shape"] == [6]

    # lerobot-rollout's loading (rollout/context.py): the policy class, the saved
    # processors with its overrides, then SyncInferenceEngine.get_action's steps.
    with build_context(out):
        policy = get_policy_class("pi05").from_pretrained(str(out))
        pre, post = make_pre_post_processors(
            policy_cfg=policy.config,
            pretrained_path=str(out),
            preprocessor_overrides={
                "device_processor": {"device": "cpu"},
                "rename_observations_processor": {"rename_map": {}},
            },
        )
    policy.eval()
    rng = np.random.default_rng(0)
    frame = {
        "observation.state": rng.normal(0, 30, 6).astype(np.float32),
        "observation.images.overhead": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
        "observation.images.wrist": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
    }
    with torch.inference_mode():
        obs = prepare_observation_for_inference(
            frame, torch.device("cpu"), "put the red cube on top of the green cube", "so_follower"
        )
        action = post(policy.select_action(pre(obs))).squeeze(0)
    features = json.loads((so101["site-a"] / "meta" / "info.json").read_text())["features"]
    robot_action = make_robot_action(action, {"action": features["action"]})
    assert list(robot_action) == features["action"]["names"]
    assert all(np.isfinite(v) for v in robot_action.values())
