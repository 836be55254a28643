"""Differential privacy end to end on the in-process server: each round's epsilon in
rounds.jsonl and in the gauge, a budget that ends the run before the round that would
pass it (also after a restart), and local DP's site epsilons in the round's row."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import grpc
from prometheus_client import CollectorRegistry

from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.client.metrics import ClientMetrics
from dvla.client.site import SiteDaemon
from dvla.client.transport import GrpcTransport
from dvla.common.accounting import Accountant, site_accountant
from dvla.common.config import parse_config
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS
from dvla.experiment.report import read_rounds
from dvla.server.coordinator import Coordinator, Outcome
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.scope import expected_scope
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import Server, WireSite, base_config, pinned_scope

SIGMA, DELTA = 1.0, 1e-3


def _config(rounds: int, **privacy: Any) -> dict[str, Any]:
    cfg = base_config(rounds=rounds)
    cfg["privacy"] = {
        "mechanism": "gaussian",
        "clip_norm": 0.5,
        "noise_multiplier": SIGMA,
        "target_delta": DELTA,
        **privacy,
    }
    return cfg


def _epsilon(rounds: int) -> float:
    return Accountant.from_rates(SIGMA, DELTA, "rdp", [1.0] * rounds).epsilon()


def _start(make_server: Any, cfg: dict[str, Any]) -> tuple[Server, WireSite, WireSite]:
    s = make_server(cfg)
    a, b = WireSite(s, "site-a"), WireSite(s, "site-b")
    assert a.register().upload_initial
    b.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert a.upload_initial().committed
    return s, a, b


def _round(s: Server, sites: list[WireSite], r: int, **kw: Any) -> None:
    for i, site in enumerate(sites):
        w = site.wait(after=r - 1)
        assert w.action == pb.ROUND_ACTION_TRAIN and w.plan.round == r
        assert site.upload_delta(r, 0.01 * (i + 1), **kw).committed
    assert s.fed.wait_checkpointed(r, 30)


def test_each_round_records_its_epsilon(make_server: Any) -> None:
    s, a, b = _start(make_server, _config(3))
    for r in (1, 2, 3):
        _round(s, [a, b], r)
    rows = s.fed.roundlog.read()
    eps = [row["privacy"]["epsilon"] for row in rows]
    assert eps == [_epsilon(r) for r in (1, 2, 3)]
    assert eps == sorted(eps) and len(set(eps)) == 3
    row = rows[-1]
    assert row["weighting"] == "uniform"
    assert {s["weight"] for s in row["sites"].values()} == {1.0}
    assert row["privacy"] | {"epsilon": 0} == {
        "mechanism": "gaussian",
        "mode": "central",
        "accountant": "rdp",
        "noise_multiplier": SIGMA,
        "clip_norm": 0.5,
        "sampling_rate": 1.0,
        "epsilon": 0,
        "delta": DELTA,
    }
    assert s.registry.get_sample_value("dvla_server_privacy_epsilon") == eps[-1]
    assert [r.epsilon for r in read_rounds(s.fed.layout.rounds_jsonl)] == eps  # the report's
    assert s.registry.get_sample_value("dvla_server_privacy_clip_norm") == 0.5


def test_the_budget_ends_the_run_before_the_round_that_would_pass_it(make_server: Any) -> None:
    budget = (_epsilon(2) + _epsilon(3)) / 2  # pays for two rounds, not three
    s, a, b = _start(make_server, _config(5, target_epsilon=budget))
    for r in (1, 2):
        _round(s, [a, b], r)
    assert a.wait(after=2).action == pb.ROUND_ACTION_DONE
    assert b.wait(after=2).action == pb.ROUND_ACTION_DONE
    s.thread.join(10)
    assert not s.thread.is_alive()
    assert s.fed.done and s.fed.completed == 2
    assert s.fed.stopped_early is not None and "target_epsilon" in s.fed.stopped_early
    assert [row["round"] for row in s.fed.roundlog.read()] == [1, 2]
    # A restarted server refuses round 3 too, before any site is back.
    exp = parse_config(_config(5, target_epsilon=budget))
    again = Federation(
        exp, s.fed.state_dir, ServerMetrics(CollectorRegistry()), scope=pinned_scope()
    )
    out: list[Outcome] = []
    t = threading.Thread(target=lambda: out.append(Coordinator(again).run()), daemon=True)
    t.start()
    t.join(10)
    assert out and out[0].done and out[0].reason.startswith("privacy budget reached")
    assert again.completed == 2


def test_local_dp_rows_carry_the_sites_epsilon(make_server: Any) -> None:
    s, a, b = _start(make_server, _config(1, mode="local", noise_multiplier=4.0))
    w = [site.wait() for site in (a, b)]
    assert all(x.action == pb.ROUND_ACTION_TRAIN for x in w)
    assert a.upload_delta(1, 0.01, metrics={"train_loss": 1.0, "ldp_epsilon": 2.5}).committed
    assert b.upload_delta(1, 0.01, metrics={"train_loss": 1.0, "ldp_epsilon": 3.5}).committed
    assert s.fed.wait_checkpointed(1, 30)
    row = s.fed.roundlog.read()[0]
    assert row["privacy"]["local_epsilon"] == 3.5
    assert row["sites"]["site-b"]["ldp_epsilon"] == 3.5
    assert row["weighting"] != "uniform"  # the sites privatize: the server's mean is FedAvg's


def test_local_dp_sites_privatize_and_report_their_epsilon(
    make_server: Any, tmp_path: Path
) -> None:
    """Real site daemons: each clips and noises its delta and reports its own epsilon."""
    cfg = _config(2, mode="local", noise_multiplier=4.0)
    exp = parse_config(cfg)
    server = make_server(cfg, scope=expected_scope(exp, bootstrap_site="site-0"))
    daemons, channels, errors = [], [], []
    for site in ("site-0", "site-1"):
        channel = grpc.insecure_channel(server.address, options=CLIENT_CHANNEL_OPTIONS)
        channels.append(channel)
        backend = NumpyBackend(exp.backend, site_id=site)  # type: ignore[arg-type]
        metrics = ClientMetrics(CollectorRegistry())
        daemons.append(
            SiteDaemon(GrpcTransport(channel), exp, site, backend, tmp_path / site, metrics, 30)
        )

    def run(d: SiteDaemon) -> None:
        try:
            d.run()
        except BaseException as err:  # reported below
            errors.append(err)

    threads = [threading.Thread(target=run, args=(d,), daemon=True) for d in daemons]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for c in channels:
        c.close()
    assert not errors, errors
    assert server.fed.completed == 2
    rows = server.fed.roundlog.read()
    for r, row in enumerate(rows, start=1):
        want = site_accountant(exp.privacy, r).epsilon()
        assert row["privacy"]["local_epsilon"] == want
        assert {s["ldp_epsilon"] for s in row["sites"].values()} == {want}
    ledger = json.loads((tmp_path / "site-1" / "personal" / "privacy.json").read_text())
    assert ledger == {"rounds": [1, 2]}
