"""The synthetic SO-101 sites: what lerobot-record writes, who owns which task, and the
calibration offsets as lerobot's own statistics see them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.client.so101 import JOINT_NAMES, make_synthetic_so101, site_tasks, task_text
from dvla.client.so101_calibration import SO101_JOINTS, load_calibration_file
from dvla.experiment.cli import main

pytestmark = pytest.mark.lerobot
SMALL = {"episodes_per_task": 2, "frames_per_episode": 8, "image_size": (12, 16)}
# Scales other than 1 on two joints: the mean moves by offset + (scale - 1) * mean.
CALIB = {
    "site-a": {"wrist_roll": (-50.9, 1.0), "elbow_flex": (4.0, 1.1)},
    "site-b": {"wrist_roll": (50.9, 1.0), "gripper": (0.0, 0.9)},
    "site-c": {"wrist_flex": (-7.5, 1.0)},
}


def _meta(path: Path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(f"local/{path.name}", root=path)


@pytest.fixture(scope="module")
def sites(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Path]]:
    root = tmp_path_factory.mktemp("so101")
    calibrated = make_synthetic_so101(root / "calibrated", calibration=CALIB, **SMALL)
    true = make_synthetic_so101(root / "true", calibration={}, pooled=False, **SMALL)
    return {"calibrated": calibrated, "true": true}


def test_sites_are_shaped_as_lerobot_record_writes(sites) -> None:
    paths = sites["calibrated"]
    assert set(paths) == {"site-a", "site-b", "site-c", "pooled"}
    for path in paths.values():
        meta = _meta(path)
        assert meta.robot_type == "so_follower" and meta.fps == 30
        for key in ("observation.state", "action"):
            assert meta.features[key]["dtype"] == "float32"
            assert tuple(meta.features[key]["shape"]) == (6,)
            assert meta.features[key]["names"] == [f"{j}.pos" for j in SO101_JOINTS]
        for cam in ("overhead", "wrist"):
            assert tuple(meta.features[f"observation.images.{cam}"]["shape"]) == (12, 16, 3)
    assert JOINT_NAMES[4] == "wrist_roll.pos"


def test_each_site_holds_only_the_tasks_it_owns(sites) -> None:
    owned = site_tasks("color_pairs")
    assert owned["site-a"] == [("red", "green"), ("green", "red")]  # both orders of a pair
    for site, tasks in owned.items():
        meta = _meta(sites["calibrated"][site])
        assert set(meta.tasks.index) == {task_text(*t) for t in tasks}
        assert meta.total_episodes == 2 * 2 and meta.total_frames == 4 * 8
        assert all(len(ep["tasks"]) == 1 for ep in meta.episodes)
    pooled = _meta(sites["calibrated"]["pooled"])
    assert pooled.total_episodes == 12 and len(pooled.tasks) == 6
    two = site_tasks("tasks")
    assert list(two) == ["site-a", "site-b"] and [len(t) for t in two.values()] == [3, 3]
    assert not set(two["site-a"]) & set(two["site-b"])


@pytest.mark.parametrize("site", ["site-a", "site-b", "site-c"])
def test_calibration_moves_lerobots_statistics_by_the_offset(sites, site: str) -> None:
    cal = _meta(sites["calibrated"][site]).stats
    true = _meta(sites["true"][site]).stats
    offset = np.zeros(6)
    scale = np.ones(6)
    for joint, (off, sc) in CALIB[site].items():
        offset[SO101_JOINTS.index(joint)], scale[SO101_JOINTS.index(joint)] = off, sc
    for key in ("action", "observation.state"):
        np.testing.assert_allclose(
            cal[key]["mean"], offset + scale * true[key]["mean"], rtol=0, atol=1e-3
        )
        np.testing.assert_allclose(cal[key]["std"], scale * true[key]["std"], rtol=0, atol=1e-3)
        np.testing.assert_allclose(
            cal[key]["min"], offset + scale * true[key]["min"], rtol=0, atol=1e-3
        )


def test_default_wrist_roll_of_sites_a_and_b_is_the_papers_gap(tmp_path: Path) -> None:
    """Same true distribution at both sites, so the sorted samples differ by the offset:
    the 1-D Wasserstein distance is exactly 101.8 degrees (paper, Fig. calib)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    paths = make_synthetic_so101(tmp_path / "d", split="tasks", pooled=False, **SMALL)
    rolls = []
    for site in ("site-a", "site-b"):
        ds = LeRobotDataset(f"local/{site}", root=paths[site])
        rolls.append(np.sort(np.asarray(ds.hf_dataset["action"])[:, 4]))
    assert rolls[0].shape == (3 * 2 * 8,)
    assert float(np.mean(np.abs(rolls[1] - rolls[0]))) == pytest.approx(101.8, abs=1e-3)
    assert rolls[0].max() < 0 < rolls[1].min()  # opposite sides of zero, no overlap


@pytest.mark.parametrize(
    "text, error",
    [
        ("site-a:\n  wrist_rol: {offset: 3}\n", "unknown joint 'wrist_rol'"),
        ("site-a:\n  wrist_roll: {offset: 3, scale: 0}\n", "scale > 0"),
        ("site-z:\n  wrist_roll: {offset: 3}\n", "names site 'site-z'"),
        ("site-a:\n  camera_shift: [1.5, 2]\n", "camera_shift.site-a"),
        ("- 1\n- 2\n", "expected site -> joint"),
        ("site-a: {wrist_roll: [1, 2\n", "cannot read"),
    ],
)
def test_a_bad_calibration_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, error: str
) -> None:
    f = tmp_path / "calib.yaml"
    f.write_text(text)
    assert (
        main(["make-dataset", str(tmp_path / "out"), "--shape", "so101", "--calibration", str(f)])
        == 2
    )
    assert error in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_flags_of_the_other_shape_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["make-dataset", str(tmp_path / "a"), "--shape", "so101", "--tasks", "6"]) == 2
    assert "--shape so101 does not take --tasks (libero only)" in capsys.readouterr().err
    assert main(["make-dataset", str(tmp_path / "b"), "--split", "tasks"]) == 2
    assert "--shape libero does not take --split (so101 only)" in capsys.readouterr().err


def test_make_dataset_so101_from_a_calibration_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "calib.json"  # JSON is YAML
    f.write_text('{"site-a": {"shoulder_pan": {"offset": 10}, "camera_shift": [1, 0]}}')
    calibration, shift = load_calibration_file(f)
    assert calibration == {"site-a": {"shoulder_pan": {"offset": 10}}} and shift == {
        "site-a": [1, 0]
    }
    out = tmp_path / "so"
    args = ["make-dataset", str(out), "--shape", "so101", "--split", "tasks"]
    args += ["--calibration", str(f), "--episodes-per-task", "1", "--frames", "4"]
    args += ["--image-size", "8"]
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"{s}: {out / s}" for s in ("site-a", "site-b", "pooled")]
    assert _meta(out / "pooled").total_episodes == 6
