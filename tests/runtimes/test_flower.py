"""One experiment file, run by our own runtime and by Flower, ends in the same fp32 master.

The deltas a site sends under Flower are the bytes it sends over gRPC (the task carries
our stream, runtimes/push/tasks.py) and the fold is ours (runtimes/push/server.py), so
the final master must be bit-identical, and rounds.jsonl must hold the same per-round
figures (timings aside). Each run is a real `decent-vla run`: Flower's simulation
runtime (Ray), and its deployment runtime (a SuperLink and two SuperNodes on 127.0.0.1).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dvla.runtimes.push import parts
from tests.runtimes.equivalence import figures, master, run, split_messages, tails

pytest.importorskip("flwr", reason="Flower is the .[flower] extra (make install has it)")
pytestmark = pytest.mark.loopback


# FedAvg's equivalence in make test; FedAdam's (server state across rounds) in make
# test-runtimes, which CI runs too.
@pytest.mark.parametrize(
    "strategy",
    [
        {"name": "fedavg"},
        pytest.param({"name": "fedadam", "lr": 0.05}, marks=pytest.mark.runtimes_slow),
    ],
    ids=["fedavg", "fedadam"],
)
def test_flower_simulation_matches_local(
    tmp_path: Path,
    strategy: dict[str, Any],
    local_run: Callable[[dict[str, Any]], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With a message budget of 4 KiB: the broadcast and every upload of the numpy scope
    go in several Flower messages (runtimes/push/parts.py), and nothing else changes."""
    local = local_run(strategy)
    monkeypatch.setenv(parts.ENV, "4096")
    flower = run(tmp_path, strategy, "flower", "simulation")
    assert master(flower) == master(local)
    assert figures(flower) == figures(local)
    assert len(figures(local)) == 3
    sent = split_messages(flower)
    assert sent["part"] == 6 and sent["pull"] > 0, sent
    summary = json.loads((flower / "summary.json").read_text())
    assert summary["completed"] and summary["rounds_completed"] == 3


# A SuperLink and two SuperNodes (about 60 s): in make test-runtimes, beside the
# deployment's faults; make test keeps the simulation's equivalence.
@pytest.mark.runtimes_slow
def test_flower_deployment_matches_local(
    tmp_path: Path, local_run: Callable[[dict[str, Any]], Path]
) -> None:
    strategy = {"name": "fedavg"}
    local = local_run(strategy)
    flower = run(tmp_path, strategy, "flower", "deployment")
    assert master(flower) == master(local)
    assert figures(flower) == figures(local)
    logs = flower / "logs"
    for name in ("flower-superlink.log", "flower-site-0.log", "flower-site-1.log"):
        assert (logs / name).stat().st_size > 0
    # A ClientApp process per message, one keeper per site: the backend is built once
    # for the join and the three rounds (runtimes/flower/keeper.py).
    for site in ("site-0", "site-1"):
        built = (logs / f"flower-{site}.log").read_text().count('"site.backend_built"')
        assert built == 1, tails(flower)
    # Everything the run started is gone: the SuperLink and SuperNodes were stopped by PID.
    stopped = [
        json.loads(x)
        for x in (logs / "flower.log").read_text().splitlines()
        if x.startswith("{") and '"flower.stopped"' in x
    ]
    assert sorted(e["process"] for e in stopped) == ["site-0", "site-1", "superlink"]


def test_a_worker_process_keeps_one_site(tmp_path: Path) -> None:
    """A simulation worker that serves another site drops the one it held (its backend,
    host and device memory); served again, that site is built anew from its state dir."""
    from dvla.runtimes.flower import client_app as flower

    flower._SITES.clear()
    sites_dir = {"sites-dir": str(tmp_path)}
    first = flower._site({**sites_dir, "site-id": "site-0", "state-dir": str(tmp_path / "0")})
    assert (
        flower._site({**sites_dir, "site-id": "site-0", "state-dir": str(tmp_path / "0")}) is first
    )
    other = flower._site({**sites_dir, "site-id": "site-1", "state-dir": str(tmp_path / "1")})
    assert list(flower._SITES.values()) == [other]
    again = flower._site({**sites_dir, "site-id": "site-0", "state-dir": str(tmp_path / "0")})
    assert again is not first and again.state_dir == tmp_path / "0"
    flower._SITES.clear()
