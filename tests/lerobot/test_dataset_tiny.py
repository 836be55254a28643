"""The synthetic LIBERO-like dataset, its episode table and shards, and the tiny policies."""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.dataset import (
    CAMERA_KEYS,
    episode_table,
    load_shard,
    make_synthetic_libero,
)

pytestmark = pytest.mark.lerobot


def test_synthetic_dataset_is_libero_shaped(synthetic_dataset):
    ds = load_shard(str(synthetic_dataset))
    meta = ds.meta
    assert meta.fps == 10 and meta.total_episodes == 12 and meta.total_frames == 240
    assert set(CAMERA_KEYS) <= set(meta.camera_keys) and not meta.video_keys
    frame = ds[0]
    assert tuple(frame[CAMERA_KEYS[0]].shape) == (3, 64, 64)
    assert tuple(frame["observation.state"].shape) == (8,)
    assert tuple(frame["action"].shape) == (7,)
    actions = np.stack([ds[i]["action"].numpy() for i in range(0, 240, 7)])
    assert actions.min() >= -1 and actions.max() <= 1


def test_episode_table_and_shards(synthetic_dataset):
    tasks, episodes = episode_table(str(synthetic_dataset))
    assert len(tasks) == 4 and len(set(tasks)) == 4
    assert "put the red bowl on the plate" in tasks
    assert [e.index for e in episodes] == list(range(12))
    assert all(e.num_frames == 20 and len(e.tasks) == 1 for e in episodes)
    assert [e.tasks[0] for e in episodes] == [t for t in range(4) for _ in range(3)]
    shard = load_shard(str(synthetic_dataset), None, [4, 1])
    assert len(shard) == 40
    assert {int(shard[i]["episode_index"]) for i in range(len(shard))} == {1, 4}
    with pytest.raises(ValueError, match="no episodes"):
        load_shard(str(synthetic_dataset), None, [])


def test_synthetic_dataset_is_deterministic(tmp_path, synthetic_dataset):
    again = make_synthetic_libero(tmp_path / "again")
    a, b = load_shard(str(synthetic_dataset)), load_shard(str(again))
    for i in (0, 77, 239):
        for key in ("action", "observation.state", CAMERA_KEYS[0], CAMERA_KEYS[1]):
            assert np.array_equal(a[i][key].numpy(), b[i][key].numpy()), (i, key)
    with pytest.raises(FileExistsError):
        make_synthetic_libero(again)


@pytest.mark.parametrize("policy", ["smolvla", "pi05", "groot"])
def test_tiny_policy_reloads_with_lerobot(tiny_policies, policy):
    """lerobot's own from_pretrained rebuilds the tiny policy with the saved weights."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from safetensors.torch import load_file

    from dvla.client.backends.lerobot_sidecar import build_context

    path = tiny_policies(policy)
    cfg = PreTrainedConfig.from_pretrained(path)
    with build_context(path):
        loaded = get_policy_class(cfg.type).from_pretrained(path)
    state = loaded.state_dict()
    saved = load_file(str(path / "model.safetensors"))
    assert saved and all(np.array_equal(state[k].numpy(), v.numpy()) for k, v in saved.items())
    n = sum(p.numel() for p in loaded.parameters())
    assert 1e5 < n < 5e6, f"{policy} has {n} parameters; tiny means well under 5 M"
    features = {**cfg.input_features, **cfg.output_features}
    assert features["action"].shape == (7,) and features["observation.state"].shape == (8,)
