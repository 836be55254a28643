"""Faults under NVIDIA FLARE, each a real `decent-vla run`: a signal stops the run with
exit 3 and its whole process tree (the simulator's and the POC system's processes), and
`--resume` ends on the master an uninterrupted run ends on; a POC client killed
mid-round leaves the round to the quorum, or fails the run naming the site (exit 5), in
bounded time.

In `make test-runtimes` (marker runtimes_slow), not `make test`: each run starts the
simulator or a POC system, 40-90 s apiece on 2 cores.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.runtimes.faults import Run, signal_then_resume, site_killed_mid_round

pytest.importorskip("nvflare", reason="NVIDIA FLARE is the .[nvflare] extra (make install has it)")
pytestmark = [pytest.mark.loopback, pytest.mark.runtimes_slow]


@pytest.mark.parametrize(
    ("mode", "sig"),
    [("simulation", signal.SIGTERM), ("deployment", signal.SIGINT)],
    ids=["simulator-sigterm", "poc-sigint"],
)
def test_a_signal_stops_the_run_and_resume_ends_bit_identical(
    tmp_path: Path,
    mode: str,
    sig: int,
    runs: list[Run],
    local_run: Callable[[dict[str, Any]], Path],
) -> None:
    signal_then_resume(tmp_path, "nvflare", mode, sig, runs, local_run)


@pytest.mark.parametrize(
    ("min_sites", "want"), [(1, 0), (None, 5)], ids=["quorum-completes", "quorum-lost-fails"]
)
def test_a_poc_client_killed_mid_round(
    tmp_path: Path, min_sites: int | None, want: int, runs: list[Run]
) -> None:
    """site-1's NVFlare client and its job process die while round 2 is out. NVFlare
    reports no dead client killed with its parent (its heartbeat timeout is 10 min); the
    task's timeout, the round's window (fl.round_timeout_s, 20 s here), bounds the wait."""
    site_killed_mid_round(tmp_path, "nvflare", min_sites, want, runs, 300)
