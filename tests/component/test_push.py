"""The push driver (runtimes/push/server.py) in process: the federation Flower and NVFlare carry,
with sites answering tasks directly (runtimes/push/site.py), every task and reply through the
blob codec NVFlare uses."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from prometheus_client import CollectorRegistry

from dvla.client.backend import TrainPlan, TrainResult
from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.common.config import load_config, parse_config
from dvla.runtimes.push import parts
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import PushDriver, Send, run_federation
from dvla.runtimes.push.site import TaskSite
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.scope import ExpectedScope
from dvla.v1 import federation_pb2 as pb

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tests" / "numpy_2sites.yaml"


def sites_send(
    root: Path, reverse: bool = False, sites: dict[str, TaskSite] | None = None
) -> tuple[list[str], Send]:
    sites = sites if sites is not None else {s: TaskSite(s, root / s) for s in ("site-0", "site-1")}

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


@pytest.mark.parametrize(
    ("mode", "sites", "mib"), [("simulation", 2, 64), ("simulation", 8, 16), ("deployment", 2, 256)]
)
def test_the_driver_sizes_its_windows_from_the_sites_under_a_simulation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str, sites: int, mib: int
) -> None:
    """Under a simulation the framework's engine holds copies of every site's window in the
    server's process, so the windows shrink with the sites; a deployment keeps 256 MiB, and
    DVLA_PUSH_MESSAGE_BYTES wins under either (runtimes/push/parts.py)."""
    monkeypatch.delenv(parts.ENV, raising=False)
    raw = load_config(CONFIG).model_dump(mode="json")
    raw["data"]["partitioning"]["num_clients"] = sites
    raw["fl"].update(execution="flower", runtime_mode=mode)
    fed = Federation(
        parse_config(raw),
        tmp_path / "server",
        ServerMetrics(CollectorRegistry()),
        scope=ExpectedScope("bootstrap-site", bootstrap_site="site-0"),
    )
    try:
        ids = [f"site-{i}" for i in range(sites)]
        assert PushDriver(fed, ids, lambda t: {}, runtime="flower").budget == mib << 20
        monkeypatch.setenv(parts.ENV, str(3 << 20))
        assert PushDriver(fed, ids, lambda t: {}, runtime="flower").budget == 3 << 20
    finally:
        fed.stop()


class DaemonPerTask(TaskSite):
    """A site that builds its daemon anew for every task, as TaskSite once did."""

    def handle(self, task: T.Task) -> T.Task:
        self._daemon = None
        return super().handle(task)


def _masters(server: Path) -> list[bytes]:
    return [p.read_bytes() for p in sorted(server.glob("checkpoints/round-*/master.safetensors"))]


def test_a_site_takes_its_scope_digest_once_and_answers_as_before(
    tmp_path: Path, digests: list[int]
) -> None:
    """Every task of a site reuses its daemon: the scope's fp32 digest (a full pass over
    the scope) is taken once per site for the whole run, not once per task, and every
    round's master is byte for byte the one of sites that build a daemon per task."""
    calls = digests  # one entry per full pass (the conftest's fixture)
    exp = load_config(CONFIG)
    sites = {s: TaskSite(s, tmp_path / "kept" / s) for s in ("site-0", "site-1")}
    joins: dict[str, T.Task] = {}
    first: dict[str, T.Task | BaseException] = {}
    ids, answer = sites_send(tmp_path, sites=sites)

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        replies = answer(tasks)
        if not joins:
            joins.update(tasks)
            first.update(replies)
        return replies

    assert run_federation(exp, tmp_path / "kept-server", ids, send, runtime="test").done
    assert len(calls) == len(ids)  # one per site, for 1 join + 3 rounds of tasks each

    fresh = {s: DaemonPerTask(s, tmp_path / "fresh" / s) for s in ids}
    _, send_fresh = sites_send(tmp_path, sites=fresh)
    assert run_federation(exp, tmp_path / "fresh-server", ids, send_fresh, runtime="test").done
    assert len(calls) > 2 * len(ids)
    kept, per_task = _masters(tmp_path / "kept-server"), _masters(tmp_path / "fresh-server")
    assert len(kept) == exp.fl.rounds and kept == per_task

    # The rounds wrote the scope: a join now (a federation started again beside this
    # process) registers the digest of the scope as it is, as a new daemon would.
    def registered(reply: T.Task | BaseException) -> bytes:
        assert not isinstance(reply, BaseException), reply
        return bytes(pb.RegisterRequest.FromString(T.one(reply, "register")).initial_sha256)

    assert joins["site-0"]["kind"] == T.JOIN
    before = len(calls)
    got = registered(sites["site-0"].handle(joins["site-0"]))
    want = registered(fresh["site-0"].handle(joins["site-0"]))
    assert len(calls) == before + 2
    assert got == want != registered(first["site-0"])


class RoundCountingBackend(NumpyBackend):
    """Numpy steps whose number grows with the rounds this site has trained: state that
    lives across rounds and is saved as personal, as an optimizer's moments are."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.rounds_trained = 0

    def train(self, plan: TrainPlan) -> TrainResult:
        self.rounds_trained += 1
        return super().train(
            TrainPlan(plan.round, plan.local_steps * self.rounds_trained, plan.config)
        )

    def save_personal(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "state.json.tmp").write_text(json.dumps({"rounds": self.rounds_trained}))
        (directory / "state.json.tmp").replace(directory / "state.json")

    def load_personal(self, directory: Path) -> bool:
        if not (directory / "state.json").is_file():
            return False
        self.rounds_trained = json.loads((directory / "state.json").read_text())["rounds"]
        return True


def test_a_site_moved_between_worker_processes_carries_on_from_its_saved_state(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Flower's simulation engine hands a site's task to whichever worker is free. Here
    each site's tasks alternate between two workers (two TaskSites over one state
    directory): the worker that joined holds a backend built before any training, and
    must take the personal state the other worker saved, not train on from its own. Every
    round's master is the one of a site served by a single worker."""
    from dvla.client import backends

    monkeypatch.setattr(
        backends,
        "build_backend",
        lambda exp, *, site_id, data, state_dir: RoundCountingBackend(exp.backend, site_id=site_id),
    )
    exp = load_config(CONFIG)
    ids, send_one = sites_send(tmp_path / "one")
    assert run_federation(exp, tmp_path / "one-server", ids, send_one, runtime="test").done

    workers = {s: [TaskSite(s, tmp_path / "two" / s) for _ in range(2)] for s in ids}
    served = dict.fromkeys(ids, 0)

    def send_two(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        out: dict[str, T.Task | BaseException] = {}
        for s, task in tasks.items():
            worker = workers[s][served[s] % 2]
            served[s] += 1
            out[s] = T.unpack(T.pack(worker.handle(T.unpack(T.pack(task)))))
        return out

    assert run_federation(exp, tmp_path / "two-server", ids, send_two, runtime="test").done
    assert min(served.values()) == 1 + exp.fl.rounds  # a join, then each round on the other
    one, two = _masters(tmp_path / "one-server"), _masters(tmp_path / "two-server")
    assert len(one) == exp.fl.rounds and two == one
    for s in ids:
        state = json.loads((tmp_path / "two" / s / "personal" / "state.json").read_text())
        assert state == {"rounds": exp.fl.rounds}


def test_a_full_disk_under_an_upload_stops_the_push_federation_with_exit_6(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """server/transfers.py refuses an upload whose spool write meets a full disk and halts
    the federation: run_federation raises that ENOSPC (the runtime's exit 6, as
    dvla-server's), not a "too few sites" failure (exit 5) nor a clean end, and what is
    on disk (checkpoint 0, no round row) is as it was."""
    import errno
    import os

    from dvla.common import exitcodes
    from dvla.common.diskfull import disk_full, exit_after_cleanup
    from dvla.server import uploads

    server = tmp_path / "server"
    write = uploads.pwrite_all

    def full_after_round_0(fd: int, data: memoryview, offset: int) -> None:
        if (server / "checkpoints" / "round-000000").exists():  # a round's delta spool
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        write(fd, data, offset)

    monkeypatch.setattr(uploads, "pwrite_all", full_after_round_0)
    ids, send = sites_send(tmp_path / "sites")
    with pytest.raises(OSError) as raised:
        run_federation(load_config(CONFIG), server, ids, send, runtime="test")
    assert disk_full(raised.value) is raised.value and raised.value.errno == errno.ENOSPC
    assert exit_after_cleanup(exitcodes.OK, raised.value) == exitcodes.CHECKPOINT_FAILED
    assert (server / "checkpoints" / "round-000000" / "master.safetensors").is_file()
    assert not (server / "checkpoints" / "round-000001").exists()
    assert not (server / "rounds.jsonl").exists() or not (server / "rounds.jsonl").read_text()
    assert (server / "metrics.prom").is_file()
