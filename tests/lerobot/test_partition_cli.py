"""`decent-vla partition` writes the manifest an operator hands `dvla-server --partition`."""

from __future__ import annotations

from argparse import Namespace
from pathlib import Path

import pytest
import yaml

from dvla.common.config import load_config
from dvla.common.partition import PartitionManifest
from dvla.experiment.cli import main

pytestmark = pytest.mark.lerobot


def test_the_written_manifest_is_the_one_the_server_loads(synthetic_dataset, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from dvla.server.main import _partition

    config = tmp_path / "exp.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "name": "p",
                "backend": {"name": "lerobot", "policy": "smolvla", "pretrained": "x"},
                "data": {
                    "repo_id": str(synthetic_dataset),
                    "partitioning": {"num_clients": 2, "val_fraction": 0.25},
                },
            }
        )
    )
    out = tmp_path / "partition.json"
    assert main(["partition", str(config), str(out)]) == 0
    written = PartitionManifest.from_json(out.read_text())
    assert [c.num_episodes for c in written.clients] == [6, 6]  # tasks 0, 2 and 1, 3
    loaded = _partition(load_config(config), Namespace(partition=str(out)))
    assert loaded is not None and loaded.sha256 == written.sha256


def test_an_experiment_without_a_split_has_no_manifest(tmp_path: Path) -> None:
    config = tmp_path / "exp.yaml"
    config.write_text(yaml.safe_dump({"name": "n", "backend": {"name": "numpy"}}))
    assert main(["partition", str(config), str(tmp_path / "p.json")]) == 2
    assert not (tmp_path / "p.json").exists()
