"""Guard: the server's state directory keeps its names (existing runs must still resume,
and decent-vla's tools read them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvla.common.state_layout import StateLayout
from dvla.common.tensors import Manifest, TensorSpec
from dvla.server.checkpoint import Checkpoint, CheckpointStore


def test_every_path_of_the_state_directory_is_frozen() -> None:
    s = StateLayout(Path("STATE"))
    got = {
        "lock": s.lock,
        "metrics": s.metrics,
        "rounds_jsonl": s.rounds_jsonl,
        "rounds_csv": s.rounds_csv,
        "checkpoint": s.checkpoint(7),
        "checkpoint_master": s.checkpoint_master(7),
        "round_uploads": s.round_uploads(12),
        "selection": s.selection(12),
        "slot": s.slot("site-0", "delta", 3),
        "broadcast_frames": s.broadcast_frames(4),
    }
    assert {k: str(v) for k, v in got.items()} == {
        "lock": "STATE/.server.lock",
        "metrics": "STATE/metrics.prom",
        "rounds_jsonl": "STATE/rounds.jsonl",
        "rounds_csv": "STATE/rounds.csv",
        "checkpoint": "STATE/checkpoints/round-000007",
        "checkpoint_master": "STATE/checkpoints/round-000007/master.safetensors",
        "round_uploads": "STATE/uploads/round-000012",
        "selection": "STATE/uploads/round-000012/selected.json",
        "slot": "STATE/uploads/slots/site-0.delta.1.bin",
        "broadcast_frames": "STATE/broadcast/frames-0.bin",
    }


def test_the_checkpoint_store_writes_where_the_layout_says(tmp_path: Path) -> None:
    layout = StateLayout(tmp_path)
    store = CheckpointStore(layout.checkpoints)
    m = Manifest.of([TensorSpec("w", (4,), "float32")])
    store.save(Checkpoint(2, m, np.zeros(4, np.float32), {}, {"initial_sha256": ""}))
    (layout.checkpoints / "round-x").mkdir()  # not a round: skipped
    assert layout.checkpoint_dirs() == [(2, layout.checkpoint(2))]
    assert layout.checkpoint_master(2).is_file() and store.rounds() == [2]
