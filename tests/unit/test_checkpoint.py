"""The checkpoint store and the flat safetensors files on their own."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from dvla.common.safetensors_flat import read_flat, write_flat
from dvla.common.tensors import Manifest, TensorSpec
from dvla.server import checkpoint as ckpt_mod
from dvla.server.checkpoint import Checkpoint, CheckpointError, CheckpointStore

M = Manifest.of([TensorSpec("w", (3, 4), "float32"), TensorSpec("b", (4,), "bfloat16")])


def _ckpt(r: int, value: float) -> Checkpoint:
    master = np.full(M.numel, value, np.float32)
    return Checkpoint(
        r, M, master, {"m": master * 2}, {"initial_sha256": "ab", "completed_rounds": r}
    )


def test_flat_file_is_standard_safetensors(tmp_path: Path) -> None:
    flat = np.arange(M.numel, dtype=np.float32)
    write_flat(tmp_path / "x.safetensors", M, flat)
    loaded = load_file(tmp_path / "x.safetensors")
    assert loaded["w"].tolist() == flat[:12].reshape(3, 4).tolist()
    assert loaded["b"].tolist() == flat[12:].tolist()
    assert np.array_equal(read_flat(tmp_path / "x.safetensors", M), flat)
    other = Manifest.of([TensorSpec("w", (3, 4), "float32")])
    with pytest.raises(ValueError, match="differ from the manifest"):
        read_flat(tmp_path / "x.safetensors", other)


def test_store_keeps_last_n_and_loads_latest(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, keep=2)
    for r in range(4):
        store.save(_ckpt(r, float(r)))
    assert store.rounds() == [2, 3]
    c = store.load()
    assert c is not None and c.round == 3 and c.master[0] == 3.0
    assert c.strategy_state["m"][0] == 6.0 and c.meta["completed_rounds"] == 3
    assert c.manifest == M
    assert store.load(2).master[0] == 2.0  # type: ignore[union-attr]


def test_failed_write_leaves_previous_checkpoint_intact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = CheckpointStore(tmp_path, keep=3)
    store.save(_ckpt(1, 1.0))
    before = (tmp_path / "round-000001" / "master.safetensors").read_bytes()

    def disk_full(*a: object, **k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckpt_mod, "write_arrays", disk_full)
    with pytest.raises(CheckpointError, match=r"No space left.*previous checkpoint is intact"):
        store.save(_ckpt(2, 2.0))
    assert store.rounds() == [1]
    assert (tmp_path / "round-000001" / "master.safetensors").read_bytes() == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def test_half_written_directory_is_ignored(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path)
    store.save(_ckpt(1, 1.0))
    (tmp_path / "round-000002").mkdir()  # a crash before meta.json
    assert store.latest() == 1
