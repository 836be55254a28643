"""An int8 federation with error feedback whose site-1 is SIGKILLed twice and restarted
on its --state-dir: mid-upload of round 1 (its delta and residual spooled) and mid-download
of round 2 (round 1 uploaded). The restarts re-send the spooled delta without retraining
and carry on from the residual on disk: the final master and site-1's residual are those
of a clean run, byte for byte."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.faults import harness as h
from tests.procs import Proc

pytestmark = pytest.mark.loopback
ROUNDS = 3
# The int8 stream of the harness's scope: 260-byte records (a float32 scale and 256
# codes), 63 of them in each 16 KiB chunk.
INT8_BYTES = -(-h.NUMEL // 256) * 260


def _int8_config(tmp: Path) -> Path:
    path = h.config(tmp, ROUNDS)
    cfg = yaml.safe_load(path.read_text())
    cfg["transfer"]["delta_codec"] = "int8"  # block 256, error feedback on
    path.write_text(yaml.safe_dump(cfg))
    return path


def _residual(site_state: Path) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The residual's record and the bytes of each file it names."""
    spool = site_state / "spool"
    rec = json.loads((spool / "residual.json").read_text())
    return rec, {e["file"]: (spool / e["file"]).read_bytes() for e in rec["entries"]}


def _start_clean(tmp: Path, procs: list) -> tuple[h.Lab, list]:
    """The clean run's server and sites, started beside the faulty run (their arithmetic
    does not depend on who uploads the initial scope: every site's is the same)."""
    lab = h.Lab(tmp, procs, _int8_config(tmp))
    lab.start_server()
    return lab, [lab.start_site("site-0"), lab.start_site("site-1"), lab.server]


def _until(p: Proc, after: Proc, event: str) -> list[dict[str, Any]]:
    """``p``'s events, not those of ``after``, the restart appending to the same log."""
    every, later = h.events(p, event), h.events(after, event)
    return every[: len(every) - len(later)]


def _download_chunks(site_state: Path, round: int) -> int:
    sums = list((site_state / "download").glob(f"round-{round:06d}.*.xxh3"))
    return sums[0].stat().st_size // 8 if sums else 0


def test_an_error_feedback_site_killed_twice_resumes_bit_identically(
    tmp_path: Path, procs: list, fault_report
) -> None:
    row = fault_report.row("int8 + error feedback site SIGKILL mid-upload and mid-download")
    clean_procs: list = []
    tmp = tmp_path / "killed"
    lab = h.Lab(tmp, procs, _int8_config(tmp))
    # The clean run's processes start on their own thread, beside the faulty run's (each
    # start waits for its ready file: a few seconds of imports).
    pool = ThreadPoolExecutor(1)
    clean_start = pool.submit(_start_clean, tmp_path / "clean", clean_procs)
    try:
        lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        px = lab.proxy("site-1")
        px.stall_after("up", 6_000 + INT8_BYTES // 4)  # inside round 1's upload
        b = lab.start_site("site-1", via=px.address)
        px.wait_fired(60)
        # Its delta's meta is written after the residual's record: both are on disk.
        meta = tmp / "site-1" / "spool" / "round-000001.delta.json"
        h.wait_for(meta.exists, 30, "site-1's spooled delta", procs)
        h.sigkill(b)
        px.reset()
        cut = h.wait_for(
            lambda: h.events(lab.server, "upload.interrupted"),
            30,
            "the server to see site-1's upload break",
            [lab.server],
        )
        committed = cut[0]["committed_chunks"]
        px.stall_after("down", 8_000 + h.DELTA_BYTES // 3)  # inside round 2's download
        b2 = lab.start_site("site-1", via=px.address)
        h.wait_for(lambda: len(px.fired) == 2, 60, "the download stall", [lab.server, a, b2])
        # It re-sent round 1 from the spool, from the server's chunk on (a site that did
        # not find its spool would be downloading round 1 again here, to retrain it).
        resumed = h.events(b2, "upload.resume")
        assert resumed and resumed[0]["round"] == 1 and "spool" in resumed[0]["reason"], resumed
        assert resumed[0]["from_chunk"] == committed > 0, (resumed, cut)
        h.wait_for(
            lambda: _download_chunks(tmp / "site-1", 2) > 0,
            30,
            "site-1's spooled round 2 chunks",
            [lab.server, a, b2],
        )
        h.sigkill(b2)
        px.reset()
        row.injected = 2
        b3 = lab.start_site("site-1", via=px.address)
        h.finish([a, b3, lab.server])
        clean, clean_run = clean_start.result(timeout=120)
        h.finish(clean_run)
    finally:
        lab.close()
        pool.shutdown(wait=True)  # no clean process starts after the kills below
        for p in clean_procs:
            p.kill()

    # The first restart re-sent round 1 from the spool (no retraining) from the server's
    # chunk on; the second trained round 2 from the round 1 residual the first process
    # recorded.
    assert [e["round"] for e in _until(b2, b3, "train.done")] == []
    assert [e["round"] for e in h.events(b3, "train.done")] == [2, 3]
    site_log = tmp / "site-1.log"
    lost = [e for e in h.events(site_log) if e.get("event") in ("residual.lost", "residual.reset")]
    assert not lost, lost

    got_rec, got_files = _residual(tmp / "site-1")
    want_rec, want_files = _residual(clean.tmp / "site-1")
    assert [e["round"] for e in got_rec["entries"]] == [3, 2]
    assert got_rec == want_rec and got_files == want_files
    equal = h.master_bytes(lab.state, ROUNDS) == h.master_bytes(clean.state, ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = f"resumed at chunk {committed} of {cut[0]['num_chunks']}"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True


def test_a_server_killed_with_a_committed_int8_upload_carries_it_over(
    tmp_path: Path, procs: list, fault_report
) -> None:
    """The server SIGKILLed while round 1 holds site-0's committed int8 delta and half of
    site-1's: the restarted server keeps site-0's (its spool checked in the codec stream's
    chunking), site-1 resumes, and the run ends with the clean run's master."""
    row = fault_report.row("server SIGKILL with a committed int8 upload")
    clean_procs: list = []
    tmp = tmp_path / "killed"
    lab = h.Lab(tmp, procs, _int8_config(tmp))
    pool = ThreadPoolExecutor(1)
    clean_start = pool.submit(_start_clean, tmp_path / "clean", clean_procs)
    try:
        server = lab.start_server()
        p1 = lab.proxy("site-1")
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        p1.stall_after("up", 6_000 + INT8_BYTES // 2)
        b = lab.start_site("site-1", via=p1.address)
        p1.wait_fired(60)
        records = lab.state / "uploads" / "round-000001"
        h.wait_for(
            lambda: len(list(records.glob("*.delta.json"))) == 1,
            60,
            "site-0's upload",
            [a, b, server],
        )
        h.sigkill(server)
        row.injected = 1
        p1.reset()
        server2 = lab.start_server()
        h.finish([a, b, server2])
        clean, clean_run = clean_start.result(timeout=120)
        h.finish(clean_run)
    finally:
        lab.close()
        pool.shutdown(wait=True)
        for p in clean_procs:
            p.kill()

    assert not h.events(server2, "upload.spool_corrupt")
    carried = h.events(server2, "round.opened")
    assert carried and carried[0]["carried"] == ["site-0"], carried
    equal = h.master_bytes(lab.state, ROUNDS) == h.master_bytes(clean.state, ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "site-0's committed upload carried"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True
