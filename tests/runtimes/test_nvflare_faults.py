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

from tests.runtimes.equivalence import figures, master
from tests.runtimes.faults import Run, experiment, kill_tree, rounds, started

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
    config = experiment(tmp_path, "nvflare", mode)
    out = tmp_path / "run"
    run = Run(config, out)
    runs.append(run)
    run.wait_round(2)
    run.interrupt(sig)
    rc = run.finish()
    assert rc == 3, run.output()
    assert "--resume" in run.stderr.read_text()
    assert run.left() == []
    assert not run.checkpoint(3).exists(), "the signal came too late to test a resume"

    again = Run(config, out, "--resume")
    runs.append(again)
    assert again.finish() == 0, again.output()
    assert again.left() == []
    local = local_run({"name": "fedavg"})
    assert master(out) == master(local)
    assert [r["round"] for r in rounds(out)] == [1, 2, 3]
    assert figures(out) == figures(local)


@pytest.mark.parametrize(
    ("min_sites", "want"), [(1, 0), (None, 5)], ids=["quorum-completes", "quorum-lost-fails"]
)
def test_a_poc_client_killed_mid_round(
    tmp_path: Path, min_sites: int | None, want: int, runs: list[Run]
) -> None:
    """site-1's NVFlare client and its job process die while round 2 is out. NVFlare
    reports no dead client killed with its parent (its heartbeat timeout is 10 min); the
    task's timeout, the round's window (fl.round_timeout_s, 20 s here), bounds the wait."""
    fl: dict[str, Any] = {"round_timeout_s": 20, "server": {"lease_s": 5}}
    if min_sites is not None:
        fl["min_sites"] = min_sites
    config = experiment(tmp_path, "nvflare", "deployment", **fl)
    out = tmp_path / "run"
    run = Run(config, out)
    runs.append(run)
    run.wait_round(1)
    assert kill_tree(started(out, "nvflare.log", "nvflare")["site-1"])
    rc = run.finish(timeout_s=300)
    assert rc == want, run.output()
    assert run.left() == []
    launch_log = (out / "logs" / "nvflare.log").read_text()
    if want == 0:
        got = rounds(out)
        assert [r["round"] for r in got] == [1, 2, 3]
        assert got[-1]["num_sites"] == 1  # site-0 alone, by quorum
    else:
        line = next(x for x in launch_log.splitlines() if x.startswith("nvflare: the federation"))
        assert "1 of 2 sites left, quorum 2" in line and "site-1: gone in round 2" in line
        assert [r["round"] for r in rounds(out)] == [1]  # round 1's checkpoint stands
