"""A lossy delta codec with error feedback ends in the same fp32 master under every runtime.

Under Flower and NVFlare the site daemon codes its delta as over gRPC (client/site.py:
int8 records of delta + residual) and keeps the residual in its spool directory
(client/residual.py), which a runtime that starts a process per message (Flower's
deployment ClientApp) must find again; the server decodes and folds as under our own
runtime (runtimes/push/server.py). So the final master is bit-identical to the local run's,
rounds.jsonl agrees (timings aside), and the upload is the codec's, smaller than bf16's.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.runtimes.equivalence import bytes_up, figures, master, run

pytestmark = pytest.mark.loopback

FEDAVG = {"name": "fedavg"}
INT8 = {"delta_codec": {"name": "int8", "block_size": 256, "error_feedback": True}}
EXTRA = {"flower": ("flwr", ".[flower]"), "nvflare": ("nvflare", ".[nvflare]")}


# 30 to 100 s each: in make test-runtimes (CI runs it); make test keeps the codec's own
# loopback runs (tests/loopback, tests/faults/test_codec_restarts.py).
@pytest.mark.parametrize(
    ("execution", "mode"),
    [
        pytest.param("flower", "simulation", marks=pytest.mark.runtimes_slow),
        pytest.param("flower", "deployment", marks=pytest.mark.runtimes_slow),
        pytest.param("nvflare", "simulation", marks=pytest.mark.runtimes_slow),
        pytest.param("nvflare", "deployment", marks=pytest.mark.runtimes_slow),
    ],
    ids=["flower-simulation", "flower-deployment", "nvflare-simulator", "nvflare-poc"],
)
def test_int8_error_feedback_matches_local(
    tmp_path: Path, execution: str, mode: str, local_run: Callable[..., Path]
) -> None:
    module, extra = EXTRA[execution]
    pytest.importorskip(module, reason=f"{extra} extra (make install has it)")
    local = local_run(FEDAVG, INT8)
    out = run(tmp_path, FEDAVG, execution, mode, INT8)
    # The codec moved the numbers (int8 with feedback is not bf16), and the runtime moved
    # them the same way: a residual lost between rounds would give a third master.
    assert master(local) != master(local_run(FEDAVG))
    assert master(out) == master(local)
    assert figures(out) == figures(local)
    assert len(figures(local)) == 3
    # Every round uploaded int8 records, not bf16: 1 byte and a scale per 256 elements
    # against 2 bytes an element.
    bf16 = bytes_up(local_run(FEDAVG))
    assert all(c < b for c, b in zip(bytes_up(out), bf16, strict=True)), (bytes_up(out), bf16)
    # Each site's spool records the last two rounds' residuals, round 3 coded over round 2's.
    for site in ("site-0", "site-1"):
        record = json.loads((out / "sites" / site / "spool" / "residual.json").read_text())
        assert [e["round"] for e in record["entries"]] == [3, 2]
