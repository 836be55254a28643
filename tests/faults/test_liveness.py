"""Liveness: a site that dies mid-round and never comes back, a site that joins late, a
straggler whose upload arrives after its round closed, and a slow site whose heartbeats
keep its lease. Membership changes by design here, so the final master is checked against
the in-process replay of the rounds as the server recorded them (harness.reference_master,
which reproduces the clean run bit for bit)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from tests.faults import harness as h
from tests.faults.wire import Experiment, WireSite

pytestmark = pytest.mark.loopback
LEASE_S = 2.0


def _replay_equal(lab: h.Lab, rounds: int) -> bool:
    ref = h.reference_master(lab.config, h.membership(lab.state))
    return h.bit_equal(ref, h.read_master(lab.state, rounds, lab.config))


class Gate:
    """A wire site that registers first, so it seeds the global model when the test says
    (once every site is in: round 1 then samples all of them, whatever the quorum). It
    heartbeats until then, never uploads a delta, and its lease runs out in round 1."""

    def __init__(self, lab: h.Lab, cfg: Path) -> None:
        self.w = WireSite(lab.address, "gate", Experiment(cfg))
        assert self.w.register().upload_initial
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._keepalive, daemon=True)
        self._t.start()

    def _keepalive(self) -> None:
        while not self._stop.wait(0.3):
            self.w.heartbeat(0)

    def open(self) -> None:
        assert self.w.upload_initial().committed
        self._stop.set()
        self._t.join(timeout=10)
        self.w.close()


class Holder:
    """A wire site that joins mid-experiment, is drawn in the next round that opens, and
    holds that round open (live, never uploading) until ``release``: its lease then runs
    out and the round closes by quorum. A site process that starts slower than the
    remaining rounds run (seconds on a loaded machine) still finds a round opening after
    it registered: a round does not wait for sites beyond fl.min_sites."""

    def __init__(self, lab: h.Lab, cfg: Path) -> None:
        self.w = WireSite(lab.address, "holder", Experiment(cfg))
        assert not self.w.register().upload_initial
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._keepalive, daemon=True)
        self._t.start()

    def _keepalive(self) -> None:
        while not self._stop.wait(0.3):
            self.w.heartbeat(0)

    def release(self) -> None:
        self._stop.set()
        self._t.join(timeout=10)
        self.w.close()


def test_dead_site_and_late_joiner(tmp_path: Path, procs: list, fault_report) -> None:
    dead = fault_report.row("site SIGKILL mid-round, never restarted (quorum 2)")
    join = fault_report.row("site joins mid-experiment")
    rounds = 6
    cfg = h.config(
        tmp_path,
        rounds,
        num_clients=4,
        step_time_s=0.2,
        fl={"min_sites": 2},
        server={"lease_s": LEASE_S},
    )
    lab = h.Lab(tmp_path, procs, cfg)
    try:
        lab.start_server()
        gate = Gate(lab, cfg)
        sites = [lab.start_site(s) for s in ("site-0", "site-1", "site-2")]
        h.wait_for(
            lambda: lab.metrics()["dvla_server_active_sites"] == 4,
            60,
            "four registered sites",
            procs,
        )
        gate.open()
        victim = sites[2]
        h.wait_for(lambda: h.events(victim, "download.done"), 60, "site-2 training", procs)
        h.sigkill(victim)  # mid-round: downloaded, training, not uploaded
        dead.injected = 1
        t_kill = time.monotonic()
        live = [sites[0], sites[1], lab.server]
        h.wait_for(h.ckpt_dir(lab.state, 1).exists, 60, "round 1 without site-2", live)
        t_close = time.monotonic() - t_kill
        holder = Holder(lab, cfg)
        try:
            joiner = lab.start_site("site-3")  # joins while round 2, 3 or 4 runs
            join.injected = 1
            h.wait_for(lambda: h.events(joiner, "site.registered"), 60, "site-3", [*live, joiner])
        finally:
            holder.release()
        h.finish([sites[0], sites[1], joiner, lab.server])
    finally:
        lab.close()

    members = h.membership(lab.state)
    assert members[0] == ["site-0", "site-1"], members
    lost = [e for e in h.events(lab.server, "round.sites_lost") if e["round"] == 1]
    assert lost and "site-2" in lost[0]["sites"], lost
    # The joiner's first round is the one that opened after it registered; it never
    # trained an earlier one, and from then on it is in every round.
    reg = h.events(joiner, "site.registered")[0]["completed_rounds"]
    trained = [e["round"] for e in h.events(joiner, "train.done")]
    assert trained and trained[0] in (reg + 1, reg + 2) and trained[0] >= 2, (reg, trained)
    assert trained == list(range(trained[0], rounds + 1))
    assert all("site-3" in m for m in members[trained[0] - 1 :])
    equal = _replay_equal(lab, rounds)
    for row in (dead, join):
        row.rounds_lost = h.rounds_lost(lab.state, rounds)
        row.equal_clean = "n/a; replay: " + ("yes" if equal else "no")
    assert equal and dead.rounds_lost == 0
    fault_report.figure(
        f"dead site: round 1 closed {t_close:.2f} s after the kill (lease "
        f"{LEASE_S:.0f} s) with the quorum; joiner registered after round "
        f"{reg}, first trained round {trained[0]}"
    )
    dead.survived = join.survived = True


def test_heartbeats_keep_a_slow_site_and_a_straggler_is_dropped(
    tmp_path: Path, procs: list, fault_report
) -> None:
    slow = fault_report.row("slow site: training 2.4 s > lease 2 s, heartbeats")
    late = fault_report.row("straggler uploads after its round closed")
    rounds = 4
    # Quorum 1: without heartbeats the first upload would close each round alone.
    cfg = h.config(
        tmp_path,
        rounds,
        step_time_s=0.8,
        fl={"min_sites": 1, "round_timeout_s": 120},
        server={"lease_s": LEASE_S},
    )
    lab = h.Lab(tmp_path, procs, cfg)
    try:
        lab.start_server()
        p1 = lab.proxy("site-1")
        gate = Gate(lab, cfg)
        a = lab.start_site("site-0")
        b = lab.start_site("site-1", via=p1.address)
        h.wait_for(
            lambda: lab.metrics()["dvla_server_active_sites"] == 3,
            60,
            "three registered sites",
            procs,
        )
        gate.open()
        h.wait_for(lambda: h.events(b, "download.done"), 60, "site-1 training", procs)
        t_dl = time.monotonic()
        h.wait_for(
            lambda: time.monotonic() - t_dl > LEASE_S * 1.1, 10, "a lease to pass", poll_s=0.05
        )
        active_mid_training = lab.metrics()["dvla_server_active_sites"]
        slow.injected = 1
        h.wait_for(h.ckpt_dir(lab.state, 1).exists, 60, "round 1", procs)
        p1.stall_after("up", 4_000 + h.DELTA_BYTES // 3)  # round 2's upload hangs
        p1.wait_fired(60)
        late.injected = 1
        h.wait_for(h.ckpt_dir(lab.state, 2).exists, 60, "round 2 without site-1", procs)
        p1.release()  # the rest of site-1's round-2 upload arrives after the close
        h.finish([a, b, lab.server])
    finally:
        lab.close()

    members = h.membership(lab.state)
    assert active_mid_training == 2
    assert members[0] == ["site-0", "site-1"], members  # leases held through training
    assert members[1] == ["site-0"], members
    assert [e["round"] for e in h.events(b, "upload.late")] == [2]
    assert "round 2 is closed; late uploads are dropped" in h.events(b, "upload.late")[0]["error"]
    rejected = [
        e for e in h.events(lab.server, "request.rejected") if e["reason"] == "round_closed"
    ]
    assert len(rejected) == 1 and rejected[0]["site"] == "site-1", rejected
    assert not list((lab.state / "uploads").glob("round-000002/*"))  # nothing left behind
    assert any("site-1" in m for m in members[2:])  # and it carried on
    equal = _replay_equal(lab, rounds)
    for row in (slow, late):
        row.rounds_lost = h.rounds_lost(lab.state, rounds)
        row.equal_clean = "n/a; replay: " + ("yes" if equal else "no")
    assert equal and slow.rounds_lost == 0
    fault_report.figure(
        f"slow site: {active_mid_training:.0f} active sites {LEASE_S * 1.1:.1f} s "
        "into training; straggler's late upload refused (round_closed), "
        f"membership {members}"
    )
    slow.survived = late.survived = True
