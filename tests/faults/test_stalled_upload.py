"""A link that hangs under a site's upload (a TCP proxy holds what the server sends
back, its flow-control window updates and the reset of the stream it cuts off): the site
notices within server.stream_stall_s, cancels the stream and retries it instead of
waiting in it for ever, and once the link moves again the experiment finishes with the
clean run's master."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 1
STALL_S = 2.0


def test_a_stalled_upload_is_cancelled_and_retried(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("link hangs under an upload (proxy holds it)")
    # One second a step: time to hold the link between site-1's download and its upload.
    path = h.config(tmp_path, ROUNDS, step_time_s=1.0, server={"stream_stall_s": STALL_S})
    cfg = yaml.safe_load(path.read_text())
    # The smallest window: the upload waits on the server's window updates within 64 KiB.
    cfg["transfer"]["upload_window_bytes"] = 64 * 1024
    path.write_text(yaml.safe_dump(cfg))
    lab = h.Lab(tmp_path, procs, path)
    try:
        lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        p1 = lab.proxy("site-1")
        b = lab.start_site("site-1", via=p1.address)
        h.wait_for(lambda: h.events(b, "download.done"), 60, "site-1's download", procs)
        p1.stall_after("down", 0)  # from here the server's answers are held
        fired = p1.wait_fired(60)
        row.injected = 1
        stalled = h.wait_for(
            lambda: h.events(b, "upload.stalled"), 60, "site-1 to notice", [a, b, lab.server]
        )
        noticed_s = time.monotonic() - fired.monotonic
        p1.release()
        h.finish([a, b, lab.server])
    finally:
        lab.close()
    assert stalled[0]["stall_s"] == STALL_S
    # Noticed after the stall bound, not after a gRPC or TCP timeout of minutes.
    assert STALL_S <= noticed_s < STALL_S + 20, noticed_s
    retried = [e for e in h.events(b, "server.retry") if e["during"] == "upload"]
    assert retried and retried[0]["code"] == "DEADLINE_EXCEEDED", retried
    assert "the upload stalled" in retried[0]["detail"]
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "-"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    fault_report.figure(
        f"stalled upload: noticed {noticed_s:.2f} s after the link hung "
        f"(server.stream_stall_s = {STALL_S:g} s)"
    )
    row.survived = True
