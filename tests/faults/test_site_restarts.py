"""A site process SIGKILLed mid-upload and another mid-download, both restarted on their
--state-dir: the upload resumes from the spooled delta (no retraining), the download from
the chunks spooled before the kill."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 3


def _spooled_chunks(site_state: Path) -> int:
    sums = list((site_state / "download").glob("round-000001.*.xxh3"))
    return sums[0].stat().st_size // 8 if sums else 0


def test_sites_killed_mid_transfer_resume_after_restart(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    up_row = fault_report.row("site SIGKILL mid-upload, restart on its state dir")
    down_row = fault_report.row("site SIGKILL mid-download, restart on its state dir")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        lab.start_server()
        p0, p1 = lab.proxy("site-0"), lab.proxy("site-1")
        p0.stall_after("down", 8_000 + h.DELTA_BYTES // 3)  # inside round 1's download
        a = lab.start_site("site-0", via=p0.address)
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        p1.stall_after("up", 6_000 + h.DELTA_BYTES // 3)  # inside round 1's upload
        b = lab.start_site("site-1", via=p1.address)
        p0.wait_fired(60)
        p1.wait_fired(60)
        # Kill each once its state dir holds what the restart needs: site-1's delta in the
        # spool, some of site-0's download chunks.
        spool = tmp_path / "site-1" / "spool" / "round-000001.delta.json"
        h.wait_for(spool.exists, 30, "site-1's spooled delta", procs)
        h.wait_for(
            lambda: _spooled_chunks(tmp_path / "site-0") > 0,
            30,
            "site-0's spooled download chunks",
            procs,
        )
        h.sigkill(a)
        h.sigkill(b)
        down_row.injected = up_row.injected = 1
        held = _spooled_chunks(tmp_path / "site-0")
        p0.reset()  # what the dead sites had in flight goes nowhere
        p1.reset()
        cut = h.wait_for(
            lambda: h.events(lab.server, "upload.interrupted"),
            30,
            "the server to see site-1's upload break",
            [lab.server],
        )
        committed = cut[0]["committed_chunks"]
        a2 = lab.start_site("site-0", via=p0.address)
        b2 = lab.start_site("site-1", via=p1.address)
        h.finish([a2, b2, lab.server])
    finally:
        lab.close()

    # site-1: the delta came from the spool, the upload went on from the server's chunk.
    resumed = h.events(b2, "upload.resume")
    assert resumed and resumed[0]["from_chunk"] == committed > 0, (resumed, cut)
    assert resumed[0]["round"] == 1 and "spool" in resumed[0]["reason"]
    assert [e["round"] for e in h.events(b2, "train.done")] == [2, 3]  # round 1 not retrained
    up_after = h.xfer(h.prom(tmp_path / "site-1" / "metrics.prom"), "client", "up")
    up_resent = up_after - (ROUNDS * h.DELTA_BYTES - committed * h.CHUNK)
    assert up_resent == 0, up_resent
    # site-0: the download went on from the chunks spooled before the kill.
    d = h.events(a2, "download.resumed")
    assert d and d[0]["from_chunk"] == held > 0 and d[0]["round"] == 1, (d, held)
    down_after = h.xfer(h.prom(tmp_path / "site-0" / "metrics.prom"), "client", "down")
    down_resent = down_after - (ROUNDS * h.DELTA_BYTES - held * h.CHUNK)
    assert down_resent == 0, down_resent
    # Once complete no checksum file vouches for the data file, which stays for reuse.
    left = sorted(p.name for p in (tmp_path / "site-0" / "download").iterdir())
    assert left == ["global.bf16"], left

    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    lost = h.rounds_lost(lab.state, ROUNDS)
    up_row.bytes_resent = f"{up_resent} B after restart (resumed at chunk {committed})"
    down_row.bytes_resent = f"{down_resent} B after restart (resumed at chunk {held})"
    for row in (up_row, down_row):
        row.rounds_lost = lost
        row.equal_clean = "yes" if equal else "no"
    assert equal and lost == 0
    fault_report.figure(
        f"site restart mid-upload: resumed at chunk {committed} of "
        f"{cut[0]['num_chunks']} from the spool, no retraining; restart "
        f"mid-download: resumed at chunk {held} from the download spool"
    )
    up_row.survived = down_row.survived = True
