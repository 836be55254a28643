"""A lossy broadcast codec end to end: `decent-vla run` with `transfer.broadcast_codec: int8`
sends each round's global as int8 records of the fp32 master (about half the bf16
broadcast's bytes), the sites decode and train on it, and the run completes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.procs import decent_vla

pytestmark = pytest.mark.loopback
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tests" / "numpy_2sites.yaml"


def _run(tmp: Path, name: str, transfer: dict[str, Any]) -> list[dict[str, Any]]:
    """`decent-vla run` of numpy_2sites.yaml with this transfer section; rounds.jsonl."""
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["transfer"] = transfer
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp / name
    r = decent_vla("run", str(path), "--out", str(out), timeout_s=180)
    logs = "".join(p.read_text()[-3000:] for p in sorted((out / "logs").glob("*.log")))
    assert r.returncode == 0, r.stderr[-3000:] + logs
    rows = (out / "server" / "rounds.jsonl").read_text().splitlines()
    return [json.loads(x) for x in rows]


def test_an_int8_broadcast_halves_the_download_and_the_run_completes(tmp_path: Path) -> None:
    bf16 = _run(tmp_path, "bf16", {"chunk_size_bytes": 4096})
    int8 = _run(tmp_path, "int8", {"chunk_size_bytes": 4096, "broadcast_codec": "int8"})
    assert [r["round"] for r in int8] == [1, 2, 3]
    # 3,568 parameters: bf16 is 7,136 bytes a site; int8 is 14 records of 256 codes and
    # a float32 scale, 3,640 bytes; two sites download each round.
    assert [r["bytes_down_raw"] for r in bf16] == [2 * 7136] * 3
    assert [r["bytes_down_raw"] for r in int8] == [2 * 3640] * 3
    # On the wire (zstd) the bf16 broadcast compresses a little better: still well under.
    for b, c in zip(bf16, int8, strict=True):
        assert c["bytes_down_wire"] < 0.65 * b["bytes_down_wire"], (c, b)
    # The sites trained from the decoded global: each round's loss is the bf16 run's
    # within the code's error (a site that wrote the records as values would be far off).
    for b, c in zip(bf16, int8, strict=True):
        assert c["train_loss"] == pytest.approx(b["train_loss"], rel=1e-3)
    assert int8[-1]["train_loss"] < int8[0]["train_loss"]
