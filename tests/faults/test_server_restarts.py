"""The server SIGKILLed at several points of a round and restarted on its state dir and
port: the experiment finishes bit-identical to the clean run; time to recover measured."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 3

POINTS = {
    # site-0's delta committed, site-1's stalled half-way (proxy): the round reopens
    # after the restart with both sites, site-0's upload carried over.
    "uploads": "server SIGKILL during a round's uploads",
    "checkpoint": "server SIGKILL right after a checkpoint",
    # Every delta of the round committed, its checkpoint not yet renamed into place.
    "aggregation": "server SIGKILL during aggregation / checkpoint write",
}


def _records(state: Path, round: int) -> int:
    return len(list((state / "uploads" / f"round-{round:06d}").glob("*.delta.json")))


@pytest.mark.parametrize("point", list(POINTS))
def test_server_killed_and_restarted_finishes_bit_identical(
    tmp_path: Path, procs: list, clean, fault_report, point: str
) -> None:
    row = fault_report.row(POINTS[point])
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        server = lab.start_server()
        p1 = lab.proxy("site-1")
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        if point == "uploads":
            p1.stall_after("up", 6_000 + h.DELTA_BYTES // 2)
        b = lab.start_site("site-1", via=p1.address)
        live = [a, b, server]
        if point == "uploads":
            p1.wait_fired(60)
            h.wait_for(lambda: _records(lab.state, 1) == 1, 60, "site-0's upload", live)
            want = 1  # the round that has to complete after the restart
        elif point == "checkpoint":
            h.wait_for(h.ckpt_dir(lab.state, 1).exists, 60, "checkpoint 1", live, poll_s=0.0005)
            want = 2
        else:
            h.wait_for(
                lambda: _records(lab.state, 2) == 2, 60, "round 2's uploads", live, poll_s=0.0002
            )
            want = 2
        h.sigkill(server)
        row.injected = 1
        hit = point
        if point == "aggregation":
            tmp_ckpt = list((lab.state / "checkpoints").glob(".tmp-*"))
            hit = (
                ("checkpoint write" if tmp_ckpt else "aggregation")
                if not h.ckpt_dir(lab.state, 2).exists()
                else "after the checkpoint"
            )
        p1.reset()
        t0 = time.monotonic()
        server2 = lab.start_server()
        t_ready = time.monotonic() - t0
        assert server2.ready["grpc_address"] == server.ready["grpc_address"]
        h.wait_for(h.ckpt_dir(lab.state, want).exists, 60, f"checkpoint {want}", [a, b, server2])
        t_round = time.monotonic() - t0
        h.finish([a, b, server2])
    finally:
        lab.close()

    resumed = ""
    if point == "uploads":  # the round was redone with both sites, site-0's delta carried
        assert h.membership(lab.state)[0] == ["site-0", "site-1"]
        assert [e["round"] for e in h.events(a, "upload.done")] == [1, 2, 3]
        # site-1 carried on from what the killed server had spooled, not from chunk 0
        at = [e["from_chunk"] for e in h.events(b, "upload.resume") if e["round"] == 1]
        assert at and max(at) > 0, f"site-1 resumed its round-1 upload at {at}"
        resumed = (
            f"; site-1 resumed its upload at chunk {max(at)} of {-(-h.DELTA_BYTES // h.CHUNK)}"
        )
    up = sum(
        h.xfer(h.prom(tmp_path / s / "metrics.prom"), "client", "up") for s in ("site-0", "site-1")
    )
    down = sum(
        h.xfer(h.prom(tmp_path / s / "metrics.prom"), "client", "down")
        for s in ("site-0", "site-1")
    )
    up_resent = up - h.INITIAL_BYTES - 2 * ROUNDS * h.DELTA_BYTES
    down_resent = down - 2 * ROUNDS * h.DELTA_BYTES
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = f"{up_resent} B up, {down_resent} B down"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    assert up_resent <= h.DELTA_BYTES and down_resent <= h.DELTA_BYTES
    fault_report.figure(
        f"server restart ({point}, hit: {hit}): serving again {t_ready:.2f} s "
        f"after the restart, round {want} checkpointed {t_round:.2f} s after{resumed}"
    )
    row.survived = True
