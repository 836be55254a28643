"""A pinned initial digest follows the chunks it was taken in (common/codec.py
StreamDigest): an experiment whose chunks are not the pin's is refused when it is
loaded, with the setting that fixes it, instead of every site being refused later."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from dvla.common.config import ExperimentConfig, parse_config
from dvla.experiment.pin import compute_pin

MiB = 1 << 20
PIN = {"manifest_sha256": "ab" * 32, "num_tensors": 1, "num_params": 300_000}


def _exp(sites: int, pin: dict[str, Any] | None = None, **transfer: int) -> ExperimentConfig:
    return parse_config(
        {
            "name": "pinned",
            "backend": {"name": "numpy", "shapes": [[300_000]], "seed": 3},
            "data": {"partitioning": {"num_clients": sites}},
            "transfer": transfer,
            **({"scope_pin": pin} if pin is not None else {}),
        }
    )


def test_a_pin_of_an_earlier_version_under_sized_chunks_is_refused() -> None:
    legacy = {**PIN, "initial_sha256": "cd" * 32}  # no chunk_size_bytes: 4 MiB chunks
    with pytest.raises(ValueError, match=r"4 MiB chunks .* gets 1048576 from its 32 sites") as e:
        _exp(32, legacy)
    assert "set transfer.chunk_size_bytes: 4194304, or run `decent-vla pin` again" in str(e.value)
    # Cut as the file says (set by hand, or 4 MiB at a few sites): nothing to refuse.
    assert _exp(32, legacy, chunk_size_bytes=4 * MiB).scope_pin is not None
    assert _exp(2, legacy).scope_pin is not None
    # A pin of the scope alone has no digest to mismatch.
    assert _exp(32, PIN).scope_pin is not None


def test_a_pin_names_its_chunks_and_must_match_them() -> None:
    pin = {**PIN, "initial_sha256": "cd" * 32, "chunk_size_bytes": 4 * MiB}
    with pytest.raises(
        ValueError, match=r"taken in 4194304-byte chunks .* cuts its streams in 1048576"
    ):
        _exp(32, pin)
    assert _exp(8, pin).scope_pin is not None  # 8 sites: 4 MiB


def test_decent_vla_pin_records_the_chunks_it_digested() -> None:
    exp = _exp(32)
    pin = compute_pin(exp)
    assert pin.chunk_size_bytes == MiB == exp.transfer.chunk_size_bytes
    pinned = _exp(32, pin.model_dump(mode="json"))
    assert pinned.scope_pin == pin
    # Without a digest-bearing field set, the dump stays what it was.
    assert "chunk_size_bytes" not in _exp(2, PIN).model_dump(mode="json")["scope_pin"]


def test_a_run_resumed_across_the_sizing_names_its_chunks(tmp_path: Path) -> None:
    from dvla.experiment.launcher import RunError, prepare_run_dir

    # Started when every unset chunk size was 4 MiB (the same file, resolved then).
    prepare_run_dir(_exp(32, chunk_size_bytes=4 * MiB), tmp_path / "exp.yaml", tmp_path, False)
    with pytest.raises(RunError, match=r"set transfer\.chunk_size_bytes: 4194304 to resume"):
        prepare_run_dir(_exp(32), tmp_path / "exp.yaml", tmp_path, True)
    prepare_run_dir(_exp(32, chunk_size_bytes=4 * MiB), tmp_path / "exp.yaml", tmp_path, True)
    # Another change is told as before, without the chunks.
    with pytest.raises(RunError) as e:
        prepare_run_dir(_exp(31, chunk_size_bytes=4 * MiB), tmp_path / "exp.yaml", tmp_path, True)
    assert "chunks" not in str(e.value)
