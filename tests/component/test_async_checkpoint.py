"""A round's checkpoint is written while the next round runs (server/coordinator.py): the
next round opens and takes uploads at once, it folds only once that checkpoint is on
disk, and a round counts as completed only then."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvla.server.checkpoint import CheckpointStore
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import initial, two_sites_in_round


def _held_write(
    monkeypatch: pytest.MonkeyPatch, round: int
) -> tuple[threading.Event, threading.Event]:
    """Make the checkpoint write of ``round`` wait for ``release`` once it began (``begun``)."""
    begun, release = threading.Event(), threading.Event()
    real = CheckpointStore.save

    def held(self: CheckpointStore, ckpt: Any) -> Path:
        if ckpt.round == round:
            begun.set()
            assert release.wait(30), "the test never released the checkpoint write"
        return real(self, ckpt)

    monkeypatch.setattr(CheckpointStore, "save", held)
    return begun, release


def test_the_next_round_runs_while_the_checkpoint_is_written(
    make_server, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    begun, release = _held_write(monkeypatch, round=1)
    s, a, b = two_sites_in_round(make_server)
    assert a.upload_delta(1, 0.5).committed and b.upload_delta(1, 0.5).committed
    assert begun.wait(30)
    # Round 2 is open and takes uploads while round 1's checkpoint is being written.
    w = a.wait(after=1)
    assert w.action == pb.ROUND_ACTION_TRAIN and w.plan.round == 2
    assert (s.fed.folded, s.fed.completed) == (1, 0)
    assert a.upload_delta(2, 0.25).committed and b.upload_delta(2, 0.25).committed
    # It is not folded yet: the master still holds round 1, whose checkpoint is pending,
    # and round 1 is not "completed" (no checkpoint, no rounds.jsonl row) until it is on disk.
    assert not s.fed.wait_checkpointed(1, 0.2)
    np.testing.assert_allclose(s.fed.master, initial() + 0.5, rtol=0, atol=1e-6)
    assert s.fed.store.rounds() == [0]
    assert s.fed.roundlog.read() == []
    release.set()
    assert s.fed.wait_checkpointed(2, 30)
    assert s.fed.store.rounds()[-2:] == [1, 2]
    assert [r["round"] for r in s.fed.roundlog.read()] == [1, 2]
    np.testing.assert_allclose(s.fed.master, initial() + 0.75, rtol=0, atol=1e-6)
    # Each checkpoint holds its own round's master, not the one after it.
    one = s.fed.store.load(1)
    assert one is not None
    np.testing.assert_allclose(one.master, initial() + 0.5, rtol=0, atol=1e-6)
