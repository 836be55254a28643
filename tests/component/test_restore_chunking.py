"""A checkpoint whose streams were cut in other chunks than the experiment's is refused
with why: the initial digest is taken chunk by chunk (common/codec.py StreamDigest), and
an experiment that sets no chunk size gets one from its sites (common/link_sizing.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from dvla.common.config import ExperimentConfig, parse_config
from dvla.common.state_layout import StateLayout
from dvla.server.checkpoint import Checkpoint, CheckpointStore
from dvla.server.federation import Federation, _chunking_hint
from dvla.server.metrics import ServerMetrics
from dvla.server.scope import expected_scope

MiB = 1 << 20


def _exp(sites: int, **transfer: int) -> ExperimentConfig:
    # 1.2 MB of float32: one chunk of 2 or 4 MiB, two of 1 MiB.
    return parse_config(
        {
            "name": "chunking",
            "backend": {"name": "numpy", "shapes": [[300_000]], "seed": 7},
            "data": {"partitioning": {"num_clients": sites}},
            "transfer": transfer,
        }
    )


def _checkpoint_of(exp: ExperimentConfig, state: Path, **meta: Any) -> None:
    """Round 1's checkpoint of ``exp``, its meta as given (an earlier version wrote no
    chunk size)."""
    scope = expected_scope(exp)
    assert scope.manifest is not None and scope.initial_sha256 is not None
    master = np.zeros(scope.manifest.numel, np.float32)
    meta = {"initial_sha256": scope.initial_sha256, "completed_rounds": 1, **meta}
    CheckpointStore(StateLayout(state).checkpoints).save(
        Checkpoint(1, scope.manifest, master, {}, meta)
    )


def _resume(exp: ExperimentConfig, state: Path) -> Federation:
    return Federation(exp, state, ServerMetrics(CollectorRegistry()), scope=expected_scope(exp))


def test_a_checkpoint_of_an_earlier_version_names_its_4_mib_chunks(tmp_path: Path) -> None:
    # 32 sites that set no chunk size: 4 MiB chunks before the sizing, 1 MiB now.
    _checkpoint_of(_exp(32, chunk_size_bytes=4 * MiB), tmp_path)
    with pytest.raises(ValueError) as err:
        _resume(_exp(32), tmp_path)
    msg = str(err.value)
    assert "other initial weights" in msg and "by an earlier version" in msg
    assert "which sets none, gets 1048576 from its 32 sites" in msg
    assert "set transfer.chunk_size_bytes: 4194304 to resume it" in msg
    # Doing what it says resumes the checkpoint.
    fed = _resume(_exp(32, chunk_size_bytes=4 * MiB), tmp_path)
    assert fed.completed == 1


def test_a_checkpoint_records_its_chunk_size_and_is_told_by_it(tmp_path: Path) -> None:
    _checkpoint_of(_exp(32, chunk_size_bytes=2 * MiB), tmp_path, chunk_size_bytes=2 * MiB)
    with pytest.raises(ValueError, match=r"written with transfer.chunk_size_bytes 2097152"):
        _resume(_exp(32), tmp_path)


def test_no_hint_where_the_chunking_cannot_be_why() -> None:
    meta: dict[str, Any] = {}
    assert _chunking_hint(_exp(2), meta) == ""  # 4 MiB, as every earlier version cut it
    assert _chunking_hint(_exp(32, chunk_size_bytes=MiB), meta) == ""  # as the file says
    assert _chunking_hint(_exp(32), {"chunk_size_bytes": MiB}) == ""  # the same cut


def test_a_chunk_size_set_by_hand_is_named_as_set() -> None:
    hint = _chunking_hint(_exp(2, chunk_size_bytes=MiB), {"chunk_size_bytes": 4 * MiB})
    assert "this experiment sets 1048576: set transfer.chunk_size_bytes: 4194304" in hint
