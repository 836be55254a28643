"""`decent-vla payload` and `decent-vla run --dry-run` under a lossy codec: each direction's
bytes per site per round, exact (whole records of the codec), before zstd."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from dvla.common.config import ExperimentConfig, load_config
from dvla.experiment.cli import main
from dvla.experiment.codec_bytes import direction_bytes
from dvla.experiment.plan import format_plan, make_plan

# 64 x 48 + 48 + 7 x 64 = 3,568 parameters: 13.9 blocks of 256, so 14 int8 records.
SHAPES = [[64, 48], [48], [7, 64]]
NUMEL = 3_568
ZSTD = "zstd may shrink each direction further; the run measures wire bytes per round"


def _exp(tmp_path: Path, transfer: dict) -> tuple[Path, ExperimentConfig]:
    cfg = {
        "name": "codec-plan",
        "backend": {"name": "numpy", "shapes": SHAPES},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": 3, "local_steps": 2},
        "transfer": transfer,
    }
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path, load_config(path)


def test_dry_run_shows_each_direction_under_its_codec(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # the tool's log (.dvla/logs) lands here, not in the tree
    path, exp = _exp(tmp_path, {"delta_codec": "int8"})
    plan = make_plan(exp, dataset_optional=True)
    up, down = plan.directions or ()
    assert (up.records, up.record_bytes, up.nbytes) == (14, 4 + 256, 14 * 260)
    assert exp.transfer.codec("delta").stream_bytes(NUMEL) == up.nbytes
    assert (down.records, down.nbytes) == (None, 2 * NUMEL)  # bf16 broadcast
    assert plan.total_bytes == (3_640 + 7_136) * 2 * 3  # both ways, 2 sites, 3 rounds
    assert main(["run", str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out == format_plan(plan) + "\n"
    assert (
        "upload       int8, block 256, error feedback: 14 records x 260 B = 3,640 B "
        "(3.64 kB) per site per round\n"
        "download     bf16: 2 B x 3,568 parameters = 7,136 B (7.14 kB) per site per round\n"
        "total        64.66 kB over the run (both directions, before compression)\n"
        f"             {ZSTD}"
    ) in out
    assert "payload      7.14 kB bf16 per direction per site per round" in out  # the paper's


def test_payload_command_on_a_numpy_experiment(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    # top-k 1% of 4,096: k = 41 offsets (uint16) + 41 bf16 values; one block holds it all.
    # int4, block 256: a float32 absmax + 128 bytes of 4-bit codes per record.
    path, _ = _exp(tmp_path, {"delta_codec": "topk", "broadcast_codec": {"name": "int4"}})
    assert main(["payload", str(path)]) == 0
    assert capsys.readouterr().out == (
        "each direction under the experiment's codecs (3,568 parameters):\n"
        "upload       topk 0.01, block 4096, error feedback: 1 record x 164 B = 164 B "
        "(164 B) per site per round\n"
        "download     int4, block 256: 14 records x 132 B = 1,848 B (1.85 kB) per site "
        "per round\n"
        f"{ZSTD}\n"
    )


def test_without_compression_the_raw_bytes_are_the_wire_bytes(tmp_path: Path) -> None:
    _, exp = _exp(tmp_path, {"compression": "none", "broadcast_codec": "nf4"})
    text = format_plan(make_plan(exp, dataset_optional=True))
    assert "download     nf4, block 64: 56 records x 36 B = 2,016 B" in text
    assert "transfer.compression: none, so no zstd" in text and "zstd may" not in text
    up, down = direction_bytes(exp, 0)  # an empty scope is still one record
    assert (up.nbytes, down.nbytes) == (0, 36)
