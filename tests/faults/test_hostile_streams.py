"""100 hostile connections held open against a real dvla-server while two honest
dvla-client processes federate (issue 13, item 2): idle streams, connections that never
finish their handshake, and dribbled handshakes. Before the stream guard, forty idle
Upload streams held every worker thread and stopped the federation; now the server cuts
them off and the honest run ends on the clean run's master. The round time under this
load is measured by bench/hostile.py, not asserted here."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults import harness as h
from tests.faults.hostile_load import HostileLoad

pytestmark = pytest.mark.loopback
ROUNDS = 3


def test_hostile_connections_do_not_starve_honest_sites(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("100 hostile connections (40 idle, 40 half-open, 20 dribbling)")
    cfg = h.config(tmp_path, ROUNDS, server={"stream_first_message_s": 1.0, "stream_stall_s": 5.0})
    lab = h.Lab(tmp_path, procs, cfg)
    try:
        lab.start_server()
        with HostileLoad(lab.address) as load:
            h.wait_for(lambda: load.cut["idle"] >= 40, 60, "idle streams cut off", procs)
            sites = [lab.start_site("site-0"), lab.start_site("site-1")]
            h.finish([*sites, lab.server])
        row.injected = load.connections
        metrics = h.prom(lab.tmp / "server" / "metrics.prom")
    finally:
        lab.close()
    assert h.membership(lab.state) == [["site-0", "site-1"]] * ROUNDS
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    timeouts = metrics['dvla_server_updates_rejected_total{reason="stream_first_message_timeout"}']
    assert timeouts >= 40, load.codes
    assert not metrics.get('dvla_server_updates_rejected_total{reason="malformed"}')
    fault_report.figure(
        f"hostile connections: {load.connections} held open through {ROUNDS} rounds; the "
        f"server cut {timeouts:.0f} idle streams at the first-message deadline and closed "
        f"{load.cut['half-open']} half-open and {load.cut['dribbling']} dribbling connections"
    )
    row.survived = True
