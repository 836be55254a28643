"""A site that a push runtime (Flower, NVFlare) reports gone mid-round: the federation
carries on by its quorum, or fails naming the site; it never waits forever.

The runtime here is the push driver's own contract run in process: every task goes to the
unchanged site (runtimes/push/site.py), except site-1's from round 2 on, which come back
as the ``SiteGone`` the Flower and NVFlare adapters return for a node that stopped.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from dvla.common.config import ExperimentConfig, load_config
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import FederationFailed, SiteGone, run_federation
from dvla.runtimes.push.site import TaskSite
from dvla.v1 import federation_pb2 as pb
from tests.runtimes.equivalence import CONFIG

SITES = ["site-0", "site-1"]


def _experiment(tmp: Path, min_sites: int | None) -> ExperimentConfig:
    cfg = yaml.safe_load(CONFIG.read_text())
    # A short lease: a site the driver no longer calls for is lost after it (3 s, not the
    # default 2 min), and the round closes by quorum without it.
    cfg["server"] = {"lease_s": 3.0, "done_grace_s": 0}
    if min_sites is not None:
        cfg["fl"]["min_sites"] = min_sites
    path = tmp / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return load_config(path)


def _round(task: T.Task) -> int:
    if "wait" not in task:
        return 0
    return int(pb.WaitRoundResponse.FromString(T.one(task, "wait")).plan.round)


def _run(tmp: Path, min_sites: int | None) -> tuple[object, list[dict[str, object]]]:
    sites = {s: TaskSite(s, tmp / "sites" / s) for s in SITES}
    sent: list[tuple[str, int]] = []

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        out: dict[str, T.Task | BaseException] = {}
        for sid, task in tasks.items():
            sent.append((sid, _round(task)))
            if sid == "site-1" and _round(task) >= 2:
                out[sid] = SiteGone("the SuperNode of site-1 is unavailable (test)")
            else:
                out[sid] = sites[sid].handle(task)
        return out

    outcome = run_federation(
        _experiment(tmp, min_sites), tmp / "server", SITES, send, runtime="test"
    )
    # The gone site got its round-2 task once, and nothing after it.
    assert [r for s, r in sent if s == "site-1" and r >= 2] == [2]
    rows = (tmp / "server" / "rounds.jsonl").read_text().splitlines()
    return outcome, [json.loads(x) for x in rows]


def test_a_gone_site_leaves_the_round_to_the_quorum(tmp_path: Path) -> None:
    outcome, rows = _run(tmp_path, min_sites=1)
    assert getattr(outcome, "done", False)
    assert [(r["round"], r["num_sites"]) for r in rows] == [(1, 2), (2, 1), (3, 1)]


def test_too_few_sites_left_fails_naming_the_site(tmp_path: Path) -> None:
    with pytest.raises(FederationFailed) as err:
        _run(tmp_path, min_sites=None)
    msg = str(err.value)
    assert "1 of 2 sites left, quorum 2" in msg
    assert "site-1: gone in round 2: the SuperNode of site-1 is unavailable" in msg
    rows = (tmp_path / "server" / "rounds.jsonl").read_text().splitlines()
    assert [json.loads(x)["round"] for x in rows] == [1]  # round 1's checkpoint stands
