"""Faults on the link: a connection cut mid-upload and mid-download (a TCP proxy between
the site and the server resets it after N bytes); the transfer resumes where it stood."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 3


def test_connection_cut_mid_upload_and_mid_download(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    up_row = fault_report.row("connection cut mid-upload (proxy RST)")
    down_row = fault_report.row("connection cut mid-download (proxy RST)")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        lab.start_server()
        p0, p1 = lab.proxy("site-0"), lab.proxy("site-1")
        # site-0 seeds the global model; its down direction carries little but the
        # broadcasts, so the mark lands inside round 1's download.
        p0.cut_after("down", 8_000 + h.DELTA_BYTES // 3)
        s0 = lab.start_site("site-0", via=p0.address)
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        # site-1 uploads nothing before round 1's delta: the mark lands inside it.
        p1.cut_after("up", 6_000 + h.DELTA_BYTES // 4)
        s1 = lab.start_site("site-1", via=p1.address)
        down_row.injected = int(bool(p0.wait_fired(60)))
        up_row.injected = int(bool(p1.wait_fired(60)))
        h.finish([s0, s1, lab.server])
    finally:
        lab.close()

    # The cuts hit the transfers they aimed at, and each resumed.
    retries0 = {e["during"] for e in h.events(s0, "server.retry")}
    retries1 = {e["during"] for e in h.events(s1, "server.retry")}
    assert "download" in retries0, h.events(s0, "server.retry")
    assert "upload" in retries1, h.events(s1, "server.retry")
    cut = h.events(lab.server, "upload.interrupted")
    assert len(cut) == 1 and cut[0]["site"] == "site-1", cut
    committed_at_cut = cut[0]["committed_chunks"]
    # Where the cut lands in what the server had committed depends on how far the server's
    # reading lags the site: an upload may run 4 MiB (its HTTP/2 window) ahead, more than
    # this test's whole delta, so a loaded server may have committed nothing yet. Either
    # way the site must resume exactly at the server's committed chunk (below).
    assert 0 <= committed_at_cut < cut[0]["num_chunks"], cut

    srv = h.prom(lab.state / "metrics.prom")
    c0 = h.prom(tmp_path / "site-0" / "metrics.prom")
    c1 = h.prom(tmp_path / "site-1" / "metrics.prom")
    # Upload: what site-1 handed to its transport beyond one delta per round. The site
    # resumes at the server's committed chunk, so what it sends twice is what was in
    # flight (handed to gRPC, not yet committed: HTTP/2 keeps up to a flow-control window
    # in flight, and a reset drops it), never a committed chunk.
    up_resent = h.xfer(c1, "client", "up") - ROUNDS * h.DELTA_BYTES
    resumed = h.events(s1, "upload.resume")
    assert resumed and resumed[-1]["from_chunk"] == committed_at_cut, (resumed, cut)
    assert 0 <= up_resent <= h.IN_FLIGHT_MAX_BYTES, up_resent
    # Download: the site asked for the chunk after the last one it held and accepted each
    # chunk once; the server streamed twice only what was in flight at the cut.
    down_resent = h.xfer(srv, "server", "down") - 2 * ROUNDS * h.DELTA_BYTES
    assert h.xfer(c0, "client", "down") == ROUNDS * h.DELTA_BYTES
    assert 0 <= down_resent < h.DELTA_BYTES, down_resent  # never the whole broadcast again

    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    lost = h.rounds_lost(lab.state, ROUNDS)
    up_row.bytes_resent = f"{up_resent} B ({up_resent // h.CHUNK} chunks in flight, 0 committed)"
    down_row.bytes_resent = (
        f"{down_resent} B ({down_resent // h.CHUNK} chunks in flight) "
        "streamed twice, 0 B accepted twice"
    )
    for row in (up_row, down_row):
        row.rounds_lost = lost
        row.equal_clean = "yes" if equal else "no"
    assert equal and lost == 0
    fault_report.figure(
        f"mid-upload cut: server held {committed_at_cut}/{cut[0]['num_chunks']} chunks, the "
        f"site resumed at chunk {committed_at_cut} and re-sent {up_resent} B = "
        f"{up_resent / h.CHUNK:.1f} chunks of {h.CHUNK} B (in flight at the cut); "
        f"mid-download cut: {down_resent} B re-streamed, 0 B accepted twice"
    )
    up_row.survived = down_row.survived = True
