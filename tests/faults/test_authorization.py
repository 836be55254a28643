"""Authorization against a real dvla-server process: one accepted upload per site per round,
a replay recognised and counted once, uploads for a closed, a future or a not-sampled
round refused. Two wire sites drive the protocol; the master must equal a clean run of
the same sites without the replays and refused requests."""

from __future__ import annotations

from pathlib import Path

import grpc
import pytest

from dvla.v1 import federation_pb2 as pb
from tests.faults import harness as h
from tests.faults.wire import Experiment, WireSite

pytestmark = pytest.mark.loopback
ROUNDS = 2
C = grpc.StatusCode


def _refused(site: WireSite, msgs: list[pb.UploadRequest]) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        site.upload(msgs)
    return e.value.code(), e.value.details() or ""


def _federate(
    tmp: Path, procs: list, attack: bool
) -> tuple[h.Lab, dict[str, tuple[grpc.StatusCode, str]]]:
    cfg = h.config(tmp, ROUNDS)
    lab = h.Lab(tmp, procs, cfg)
    lab.start_server()
    x = Experiment(cfg)
    a, b = WireSite(lab.address, "site-a", x), WireSite(lab.address, "site-b", x)
    assert a.register().upload_initial
    b.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert a.upload_initial().committed
    seen: dict[str, tuple[grpc.StatusCode, str]] = {}
    for r in range(1, ROUNDS + 1):
        for s in (a, b):
            w = s.wait(after=r - 1, max_wait=30)
            assert w.action == pb.ROUND_ACTION_TRAIN and w.plan.round == r
        if attack and r == 1:
            seen["future"] = _refused(a, a.delta_messages(5, 0.5))
        first = a.upload(a.delta_messages(r, 0.5 / r))
        assert first.committed and not first.duplicate
        if attack:
            replay = a.upload(a.delta_messages(r, 0.5 / r))
            assert replay.committed and replay.duplicate
            seen["second"] = _refused(a, a.delta_messages(r, 0.125))
        if attack and r == 2:
            seen["closed"] = _refused(a, a.delta_messages(1, 0.5))
            c = WireSite(lab.address, "site-c", x)  # joins after round 2 was sampled
            c.register()
            seen["not_sampled"] = _refused(c, c.delta_messages(2, 0.5))
            assert c.wait(after=2, max_wait=0).action == pb.ROUND_ACTION_WAIT
        assert b.upload(b.delta_messages(r, -0.25 * r)).committed
    for s in (a, b):
        assert s.wait(after=ROUNDS, max_wait=30).action == pb.ROUND_ACTION_DONE
    if attack:
        assert c.wait(after=ROUNDS, max_wait=30).action == pb.ROUND_ACTION_DONE
    h.finish([lab.server])
    return lab, seen


def test_one_update_per_site_per_round_and_replays_count_once(
    tmp_path: Path, procs: list, fault_report
) -> None:
    row = fault_report.row("replayed / duplicate / closed / future / unsampled uploads")
    clean_lab, _ = _federate(tmp_path / "clean", procs, attack=False)
    lab, seen = _federate(tmp_path / "attack", procs, attack=True)
    m = h.prom(lab.state / "metrics.prom")
    row.injected = 2 + len(seen)  # two replays, then the refused requests
    assert seen["future"][0] == C.ABORTED and "round 5 is not open yet" in seen["future"][1]
    assert (
        seen["second"][0] == C.ALREADY_EXISTS
        and "one update per site per round" in seen["second"][1]
    )
    assert (
        seen["closed"][0] == C.FAILED_PRECONDITION
        and "round 1 is closed; late uploads are dropped" in seen["closed"][1]
    )
    assert (
        seen["not_sampled"][0] == C.PERMISSION_DENIED
        and "'site-c' is not sampled for round 2" in seen["not_sampled"][1]
    )
    rejected = {
        k.split('"')[1]: v
        for k, v in m.items()
        if k.startswith("dvla_server_updates_rejected_total{")
    }
    assert rejected == {
        "round_future": 1,
        "duplicate_upload": 2,
        "round_closed": 1,
        "not_selected": 1,
    }, rejected
    # Each site counted once per round, replays included.
    assert m['dvla_server_updates_committed_total{kind="delta"}'] == 2 * ROUNDS
    rows = h.round_rows(lab.state)
    assert [r["num_sites"] for r in rows] == [2] * ROUNDS
    assert all(r["bytes_up_raw"] == 2 * h.DELTA_BYTES for r in rows)
    equal = h.master_bytes(lab.state, ROUNDS) == h.master_bytes(clean_lab.state, ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "0 B counted twice"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True
