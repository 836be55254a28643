"""A checkpoint write that fails (disk full) in a real server process, injected through the
test-only hook DVLA_FAULT_CHECKPOINT_WRITE=ROUND[:ATTEMPTS] of server/checkpoint.py."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from dvla.common import exitcodes
from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 3
FAILURES = "dvla_server_checkpoint_failures_total"


def test_failed_checkpoint_write_exits_6_and_a_restart_finishes(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    hard = fault_report.row("checkpoint write fails (ENOSPC on every retry)")
    soft = fault_report.row("checkpoint write fails twice, third try succeeds")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        server = lab.start_server(env={"DVLA_FAULT_CHECKPOINT_WRITE": "2"})
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        b = lab.start_site("site-1")
        assert server.wait(timeout=120) == exitcodes.CHECKPOINT_FAILED, server.tail()
        hard.injected = 3
        # The failure is reported three ways, and the previous checkpoint is untouched.
        failed = h.events(server, "checkpoint.failed")
        assert [(e["round"], e["attempt"]) for e in failed] == [(2, 1), (2, 2), (2, 3)]
        assert all(
            "No space left on device" in e["error"]
            and "previous checkpoint is intact" in e["error"]
            for e in failed
        )
        assert h.prom(lab.state / "metrics.prom")[FAILURES] == 3
        assert "could not write checkpoint of round 2" in server.log.read_text()
        assert h.master_bytes(lab.state, 1) == clean.master(1)
        assert not h.ckpt_dir(lab.state, 2).exists()
        assert not list((lab.state / "checkpoints").glob(".tmp-*"))
        assert a.alive() and b.alive()  # the sites ride it out, waiting for the server

        t0 = time.monotonic()
        server2 = lab.start_server(env={"DVLA_FAULT_CHECKPOINT_WRITE": "3:2"})
        h.wait_for(h.ckpt_dir(lab.state, 2).exists, 60, "checkpoint 2", [a, b, server2])
        recover_s = time.monotonic() - t0
        h.finish([a, b, server2])
        soft.injected = 2
    finally:
        lab.close()
    assert [(e["round"], e["attempt"]) for e in h.events(server2, "checkpoint.failed")] == [
        (3, 1),
        (3, 2),
    ]
    assert h.prom(lab.state / "metrics.prom")[FAILURES] == 2
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    lost = h.rounds_lost(lab.state, ROUNDS)
    for row in (hard, soft):
        row.rounds_lost = lost
        row.bytes_resent = "0 B (round 2's uploads were kept)"
        row.equal_clean = "yes" if equal else "no"
    assert equal and lost == 0
    up = sum(
        h.xfer(h.prom(tmp_path / s / "metrics.prom"), "client", "up") for s in ("site-0", "site-1")
    )
    assert up == h.INITIAL_BYTES + 2 * ROUNDS * h.DELTA_BYTES  # nothing uploaded twice
    fault_report.figure(
        f"checkpoint failure: exit {exitcodes.CHECKPOINT_FAILED} after 3 tries; "
        f"restarted server re-checkpointed round 2 {recover_s:.2f} s after start"
    )
    hard.survived = soft.survived = True
