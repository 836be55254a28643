"""The checkpoint store's test-only fault hook, and clean-up after a killed writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.common.tensors import Manifest, TensorSpec
from dvla.server.checkpoint import FAULT_ENV, Checkpoint, CheckpointError, CheckpointStore

M = Manifest.of([TensorSpec("w", (3, 4), "float32")])


def _ckpt(r: int) -> Checkpoint:
    return Checkpoint(r, M, np.full(M.numel, r, np.float32), {}, {"completed_rounds": r})


def test_injected_disk_full_fails_the_first_attempts_and_keeps_the_previous(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(FAULT_ENV, "2:2")
    store = CheckpointStore(tmp_path)
    store.save(_ckpt(1))
    for _ in range(2):
        with pytest.raises(CheckpointError, match=r"No space left on device.*intact"):
            store.save(_ckpt(2))
        assert store.rounds() == [1] and not list(tmp_path.glob(".tmp-*"))
    store.save(_ckpt(2))  # the third try goes through
    assert store.rounds() == [1, 2]


def test_a_bad_fault_spec_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(FAULT_ENV, "two")
    with pytest.raises(ValueError, match="ROUND or ROUND:ATTEMPTS"):
        CheckpointStore(tmp_path)


def test_half_written_checkpoints_of_a_killed_writer_are_removed(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path)
    store.save(_ckpt(1))
    (tmp_path / ".tmp-round-000002-4242").mkdir()
    store.drop_partial()
    assert [p.name for p in tmp_path.iterdir()] == ["round-000001"]
