"""backend.rename_map / empty_cameras on stand-ins named like the public base checkpoints.

A site whose data lacks what the policy reads after renaming is refused before a weight
is loaded, with the missing keys and a suggested map; with the paper config's map the
stand-in trains on LIBERO-named data with the dataset's 7-d action.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from dvla.client.backend import TrainPlan
from dvla.client.backends.lerobot_features import FeatureMismatch, check_site_features
from dvla.common.config import load_config, parse_config
from tests.lerobot.helpers import make_backend
from tests.standins import PI05_CAMERAS, SMOLVLA_CAMERAS, STANDINS

pytestmark = pytest.mark.lerobot
PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper"
LIBERO_META = {
    "observation.images.image": {"dtype": "image", "shape": (256, 256, 3)},
    "observation.images.image2": {"dtype": "image", "shape": (256, 256, 3)},
    "observation.state": {"dtype": "float32", "shape": (8,)},
    "action": {"dtype": "float32", "shape": (7,)},
    "timestamp": {"dtype": "float32", "shape": (1,)},
}


def _paper_backend(policy: str):
    return load_config(PAPER / f"{policy}_libero_fedavg.yaml").backend


def _pcfg(policy: str, cameras: tuple[str, ...], state: int):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64)) for k in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state,))
    cls = SmolVLAConfig if policy == "smolvla" else PI05Config
    return cls(input_features=inputs, push_to_hub=False, device="cpu")


def test_paper_maps_feed_the_base_checkpoints_names() -> None:
    for policy, cameras, state in (("smolvla", SMOLVLA_CAMERAS, 6), ("pi05", PI05_CAMERAS, 32)):
        b = _paper_backend(policy)
        check_site_features(
            _pcfg(policy, cameras, state), LIBERO_META, b.rename_map, b.empty_cameras
        )


def test_missing_cameras_are_refused_with_a_suggested_map() -> None:
    pcfg = _pcfg("smolvla", SMOLVLA_CAMERAS, 6)
    with pytest.raises(FeatureMismatch) as err:
        check_site_features(pcfg, LIBERO_META, {}, 0, source="dataset /data/libero")
    text = str(err.value)
    assert "dataset /data/libero" in text and "observation.images.camera3" in text
    suggested = (
        '{"observation.images.image": "observation.images.camera1", '
        '"observation.images.image2": "observation.images.camera2"}'
    )
    assert f"suggested backend.rename_map: {suggested} and backend.empty_cameras: 1" in text
    # The suggestion is what the paper config carries.
    paper = _paper_backend("smolvla")
    assert (dict(paper.rename_map), paper.empty_cameras) == (
        {
            "observation.images.image": "observation.images.camera1",
            "observation.images.image2": "observation.images.camera2",
        },
        1,
    )


def test_other_gaps_are_named() -> None:
    pcfg = _pcfg("pi05", PI05_CAMERAS, 32)
    rename = dict(_paper_backend("pi05").rename_map)
    no_state = {k: v for k, v in LIBERO_META.items() if k != "observation.state"}
    with pytest.raises(FeatureMismatch, match=r"observation\.state is missing"):
        check_site_features(pcfg, no_state, rename)
    wide = {**LIBERO_META, "action": {"dtype": "float32", "shape": (40,)}}
    with pytest.raises(FeatureMismatch, match="action is 40-d but the policy pads to max_action"):
        check_site_features(pcfg, wide, rename)
    with pytest.raises(FeatureMismatch, match=r"renames 'observation\.images\.top', which"):
        check_site_features(pcfg, LIBERO_META, {**rename, "observation.images.top": "x"})
    # pi0.5 pads the absent right wrist itself: no empty_cameras needed.
    check_site_features(pcfg, LIBERO_META, rename, 0)


@pytest.fixture(scope="module")
def smolvla_base(lerobot_root: Path, synthetic_dataset: Path) -> Path:
    from dvla.tiny.parts import dataset_meta, task_strings

    return STANDINS["smolvla"](
        lerobot_root / "smolvla-base", task_strings(dataset_meta(synthetic_dataset))
    )


def _exp(pretrained: Path, dataset: Path, backend: dict):
    return parse_config(
        {
            "name": "standin",
            "backend": {
                "name": "lerobot",
                "policy": "smolvla",
                "pretrained": str(pretrained),
                "batch_size": 2,
                "device": "cpu",
                "lr": 1e-3,
                **backend,
            },
            "data": {"repo_id": str(dataset)},
            "fl": {"rounds": 1, "local_steps": 1},
        }
    )


def test_site_is_refused_before_training(smolvla_base, synthetic_dataset, tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(FeatureMismatch, match=r"suggested backend\.rename_map"):
        make_backend(_exp(smolvla_base, synthetic_dataset, {}), tmp_path / "state")


def test_paper_map_trains_the_standin(smolvla_base, synthetic_dataset, tmp_path) -> None:  # type: ignore[no-untyped-def]
    paper = _paper_backend("smolvla")
    extra = {"rename_map": dict(paper.rename_map), "empty_cameras": paper.empty_cameras}
    b = make_backend(_exp(smolvla_base, synthetic_dataset, extra), tmp_path / "state")
    assert b.pcfg.output_features["action"].shape == (7,)  # from the dataset, not the 6-d base
    assert set(SMOLVLA_CAMERAS) <= set(b.pcfg.input_features)
    seen = []
    b.preprocessor.register_after_step_hook(lambda i, t: seen.append(set(t["observation"])))
    res = b.train(TrainPlan(round=0, local_steps=1))
    assert res.metrics["train_loss"] > 0
    assert {"observation.images.camera1", "observation.images.camera2"} <= seen[0]
    assert "observation.images.image" not in seen[0]
