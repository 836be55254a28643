"""A full disk under a real server process: its state directory is a 48 MiB tmpfs, filled
by a file the test allocates at a point the server's own files mark.

Whatever write meets the full disk (a checkpoint, an upload's spool or record, the final
metrics file), the server stops at once with exit 6, which systemd does not restart,
the last good checkpoint as it was; freed, a restart finishes the experiment with the
clean run's master, byte for byte.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from dvla.common import exitcodes
from tests.faults import harness as h

pytestmark = pytest.mark.loopback
# Round 3's checkpoint is the one that fails: a round after it brings the sites back to
# the restarted server (one that finishes the last round from its spool alone exits
# before they reconnect, and they never hear the experiment is done).
ROUNDS = 4


@pytest.fixture
def small_disk(tmp_path: Path, procs: list) -> Iterator[Path]:
    """The server's state directory (``Lab.state``) on a tmpfs of its own."""
    state = tmp_path / "server"
    state.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=48m", "tmpfs", str(state)]
    try:
        r = subprocess.run(mount, capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        pytest.skip("no mount command here")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {r.stderr.strip()}")
    try:
        yield state
    finally:
        for p in procs:  # nothing may hold the mount when it goes
            p.kill()
        subprocess.run(["umount", str(state)], check=True, timeout=30)


def fill(state: Path, leave_bytes: int) -> Path:
    """Allocate all of ``state``'s free space but ``leave_bytes`` (tmpfs pages are real)."""
    s = os.statvfs(state)
    size = s.f_bavail * s.f_frsize - leave_bytes
    filler = state / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.posix_fallocate(fd, 0, size)
    finally:
        os.close(fd)
    s = os.statvfs(state)
    # The server may have freed a few pages meanwhile (a checkpointed round's records).
    assert s.f_bavail * s.f_frsize <= leave_bytes + (256 << 10)
    return filler


def test_disk_full_at_a_checkpoint_exits_6_and_a_restart_finishes(
    tmp_path: Path, small_disk: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("disk full (tmpfs) after round 2's checkpoint: round 3's fails")
    # Local training takes 1.2 s a round: the fill below lands while round 3's sites
    # train, well before its checkpoint can start. It does not enter the arithmetic.
    cfg = h.config(tmp_path, ROUNDS, step_time_s=0.4)
    lab = h.Lab(tmp_path, procs, cfg)
    try:
        server = lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        b = lab.start_site("site-1")
        # Renamed into place once whole: round 2 is on disk.
        h.wait_for(h.ckpt_dir(lab.state, 2).exists, 90, "checkpoint 2", procs)
        # Room for round 3's small files (selection, upload sessions and records), none
        # for its 3 MB master.
        filler = fill(lab.state, 1 << 20)
        t_full = time.monotonic()
        assert server.wait(timeout=60) == exitcodes.CHECKPOINT_FAILED, server.tail()
        exit_s = time.monotonic() - t_full
        row.injected = 1
        failed = h.events(server, "checkpoint.failed")
        assert [(e["round"], e["attempt"]) for e in failed] == [(3, 1), (3, 2), (3, 3)]
        assert all("No space left on device" in e["error"] for e in failed)
        assert h.master_bytes(lab.state, 2) == clean.master(2)
        assert not h.ckpt_dir(lab.state, 3).exists()
        assert not list((lab.state / "checkpoints").glob(".tmp-*"))
        assert a.alive() and b.alive()  # the sites ride it out, waiting for the server

        filler.unlink()
        server2 = lab.start_server()
        h.finish([a, b, server2])
    finally:
        lab.close()
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "0 B (round 3's uploads were kept)"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    up = sum(
        h.xfer(h.prom(tmp_path / s / "metrics.prom"), "client", "up") for s in ("site-0", "site-1")
    )
    assert up == h.INITIAL_BYTES + 2 * ROUNDS * h.DELTA_BYTES  # nothing uploaded twice
    fault_report.figure(f"disk full at a checkpoint: exit 6 {exit_s:.2f} s after the fill")
    row.survived = True


def test_disk_full_during_an_upload_refuses_it_and_exits_6(
    tmp_path: Path, small_disk: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("disk full (tmpfs) during an upload's spool write")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        server = lab.start_server()
        # Nothing is written until the first upload: 16 KiB are left for its session
        # file, and its first chunk's spool write meets the full disk.
        filler = fill(lab.state, 16 << 10)
        t0 = time.monotonic()
        a = lab.start_site("site-0")
        assert server.wait(timeout=60) == exitcodes.CHECKPOINT_FAILED, server.tail()
        exit_s = time.monotonic() - t0
        row.injected = 1
        refused = [e for e in h.events(server, "request.rejected") if e["reason"] == "disk_full"]
        assert refused and all(e["code"] == "UNAVAILABLE" for e in refused)
        # The site hears the reason's message, and waits for the server to come back.
        told = [e["detail"] for e in h.events(a, "server.retry") if e["code"] == "UNAVAILABLE"]
        assert any("disk is full" in d for d in told), told
        # The final metrics file cannot be written either; that does not change the exit.
        assert [e["path"] for e in h.events(server, "metrics.write_failed")] == [
            str(lab.state / "metrics.prom")
        ]
        assert "is full (No space left on device" in server.log.read_text()
        # The site rides out the stopped server; it is restarted with it here (a site
        # whose initial upload is retried on a restarted server may hang: see the report).
        a.popen.send_signal(signal.SIGTERM)
        assert a.wait(timeout=60) == exitcodes.INTERRUPTED, a.tail()

        filler.unlink()
        server2 = lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(h.ckpt_dir(lab.state, 0).exists, 60, "initial global", [a, server2])
        b = lab.start_site("site-1")
        h.finish([a, b, server2])
    finally:
        lab.close()
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "the initial upload"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    fault_report.figure(f"disk full during an upload: exit 6 {exit_s:.2f} s after the site started")
    row.survived = True
