"""The push driver (server/push.py) in process: the federation Flower and NVFlare carry,
with sites answering tasks directly (client/tasks.py), every task and reply through the
blob codec NVFlare uses."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

from dvla.client.tasks import TaskSite
from dvla.common import tasks as T
from dvla.common.config import load_config
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.push import PushDriver, Send, run_federation
from dvla.server.scope import ExpectedScope

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tests" / "numpy_2sites.yaml"


def sites_send(root: Path, reverse: bool = False) -> tuple[list[str], Send]:
    sites = {s: TaskSite(s, root / s) for s in ("site-0", "site-1")}

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        order = sorted(tasks, reverse=reverse)  # the runtime answers in its own order
        return {s: T.unpack(T.pack(sites[s].handle(T.unpack(T.pack(tasks[s]))))) for s in order}

    return sorted(sites), send


@pytest.fixture
def bootstrap_federation(tmp_path: Path) -> Iterator[Callable[[str], Federation]]:
    """Makes the federation whose scope comes from the named site's upload; stopped after."""
    made: list[Federation] = []

    def make(site: str) -> Federation:
        fed = Federation(
            load_config(CONFIG),
            tmp_path / "server",
            ServerMetrics(CollectorRegistry()),
            scope=ExpectedScope("bootstrap-site", bootstrap_site=site),
        )
        made.append(fed)
        return fed

    yield make
    for fed in made:
        fed.stop()


def test_push_runs_the_experiment_to_its_checkpoints(tmp_path: Path) -> None:
    exp = load_config(CONFIG)
    ids, send = sites_send(tmp_path / "sites")
    outcome = run_federation(exp, tmp_path / "server", ids, send, runtime="test")
    assert outcome.done, outcome.reason
    rows = [json.loads(x) for x in (tmp_path / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3]
    assert all(sorted(r["sites"]) == ids for r in rows)
    assert (tmp_path / "server" / "checkpoints" / "round-000003" / "master.safetensors").is_file()


def test_a_site_answering_before_the_bootstrap_site_joins_once_the_scope_is_in(
    tmp_path: Path, bootstrap_federation: Callable[[str], Federation]
) -> None:
    """The scope comes from site-1's upload: site-0, registering first, is answered "retry"
    (scope_pending) until then, and the driver registers it on a later step rather than
    counting it out."""
    ids, send = sites_send(tmp_path / "sites", reverse=True)
    driver = PushDriver(bootstrap_federation("site-1"), ids, send, runtime="test")
    outcome = driver.run()
    assert outcome.done, outcome.reason
    assert driver.refused == {}
    rows = [json.loads(x) for x in (tmp_path / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [r["num_sites"] for r in rows] == [2, 2, 2]


def test_a_site_that_registers_as_another_is_counted_out(
    tmp_path: Path, bootstrap_federation: Callable[[str], Federation]
) -> None:
    ids, honest = sites_send(tmp_path / "sites")

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        out = honest(tasks)
        if tasks["site-1"]["kind"] == T.JOIN:
            out["site-1"] = out["site-0"]  # site-1's node answers with site-0's registration
        return out

    driver = PushDriver(bootstrap_federation("site-0"), ids, send, runtime="test")
    driver._join()
    assert "site-1" in driver.refused and "registered as 'site-0'" in driver.refused["site-1"]
