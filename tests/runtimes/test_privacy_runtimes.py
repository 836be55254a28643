"""Differential privacy composed with secure aggregation, from one experiment file, under
our own daemons, Flower and NVFlare: every round is unmasked from both sites' masked
inputs (4-byte words on the wire, never the bf16 delta), the sites add the noise in
shares (distributed), and the epsilon each round records is the accountant's for the
rounds run (computed independently in tests/dp_reference.py), under every runtime."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from tests.dp_reference import epsilon
from tests.runtimes.equivalence import bytes_up, figures, master, run

pytestmark = pytest.mark.loopback

FEDAVG = {"name": "fedavg"}
SIGMA, DELTA = 0.8, 1e-5
PRIVACY = {
    "mechanism": "gaussian",
    "clip_norm": 20.0,
    "noise_multiplier": SIGMA,
    "target_delta": DELTA,
    "secure_aggregation": {"max_abs": 50.0, "noise": "distributed"},
}
NUMEL = 64 * 48 + 48 + 7 * 64  # configs/tests/numpy_2sites.yaml
EXTRA = {"flower": ("flwr", ".[flower]"), "nvflare": ("nvflare", ".[nvflare]")}


@pytest.mark.parametrize(
    ("execution", "mode"),
    [
        ("local", None),
        ("flower", "simulation"),
        pytest.param("nvflare", "simulation", marks=pytest.mark.runtimes_slow),
    ],
    ids=["local", "flower-simulation", "nvflare-simulator"],
)
def test_dp_with_secure_aggregation_under_every_runtime(
    tmp_path: Path, execution: str, mode: str | None, local_run: Callable[..., Path]
) -> None:
    if execution in EXTRA:
        module, extra = EXTRA[execution]
        pytest.importorskip(module, reason=f"{extra} extra (make install has it)")
    out = run(tmp_path, FEDAVG, execution, mode, privacy=PRIVACY)
    rows = figures(out)
    assert len(rows) == 3
    # The accountant's epsilon, computed here without it (tests/dp_reference.py).
    want = [epsilon([1.0] * n, SIGMA, DELTA) for n in (1, 2, 3)]
    assert [r["privacy"]["epsilon"] for r in rows] == pytest.approx(want, rel=1e-6)
    for r in rows:
        sa = r["secure_aggregation"]
        assert sa["unmasked"] and sa["inputs"] == ["site-0", "site-1"] and sa["dropped"] == []
        assert r["weighting"] == "uniform" and r["privacy"]["sampling_rate"] == 1.0
    # Masked words: 4 bytes an element (whole 64-word records), twice bf16's 2, and
    # incompressible (zstd adds its frames).
    records = -(-NUMEL // 64) * 64 * 4
    assert all(up >= 2 * records for up in bytes_up(out))
    assert master(out) != master(local_run(FEDAVG))  # the noise moved it
