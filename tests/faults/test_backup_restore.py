"""Backing up and restoring a server's state, as docs/howto/back-up-and-restore.md tells an
operator to.

Cold: stop the server with SIGTERM (exit 3), copy its state directory with `cp -a`, lose
the original, restore the copy on another path and start the server there; the sites
ride out the outage. Hot and older: copy one finished checkpoint and the round log while
the server runs, lose the server after later rounds, restore that checkpoint alone; the
sites have moved past it, so each is stopped and its progress file removed. Both end
bit-identical to the clean run."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from dvla.common import exitcodes
from tests.faults import harness as h
from tests.faults.conftest import CLEAN_ROUNDS

pytestmark = pytest.mark.loopback
ROUNDS = CLEAN_ROUNDS  # the clean run's final master is the reference
STOP_AFTER = 2  # the server is stopped once this round's checkpoint exists
SITES = ("site-0", "site-1")


def _copy(src: Path, dst: Path) -> None:
    """What the guide says: `cp -a` of a stopped server's state directory."""
    cp = shutil.which("cp")
    if cp is None:
        pytest.skip("no cp(1) on this machine")
    subprocess.run([cp, "-a", str(src), str(dst)], check=True, timeout=120)


def _tree(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "metrics.prom"
    }


def test_state_restored_on_a_new_path_resumes_bit_identical(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("server state backed up (SIGTERM, cp -a), restored on a new path")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        server = lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        b = lab.start_site("site-1")
        h.wait_for(
            h.ckpt_dir(lab.state, STOP_AFTER).exists, 60, f"checkpoint {STOP_AFTER}", [a, b, server]
        )
        server.popen.send_signal(signal.SIGTERM)
        rc = server.wait(timeout=120)  # a round being aggregated is checkpointed first
        assert rc == exitcodes.INTERRUPTED, server.tail(60)
        row.injected = 1
        stopped_at = max(h.round_rows(lab.state), key=lambda r: r["round"])["round"]
        assert STOP_AFTER <= stopped_at < ROUNDS, f"stopped after round {stopped_at}"

        # Back up, lose the original, restore elsewhere: nothing may point into the old path.
        backup = tmp_path / "backup" / "server"
        backup.parent.mkdir()
        _copy(lab.state, backup)
        assert _tree(backup) == _tree(lab.state)
        original = lab.state
        shutil.rmtree(original)
        restored = tmp_path / "restored" / "dvla-server"
        restored.parent.mkdir()
        _copy(backup, restored)
        lab.state = restored

        server2 = lab.start_server()  # same port, so the running sites find it again
        h.finish([a, b, server2])
    finally:
        lab.close()

    assert not original.exists(), "the restored server wrote into the lost state directory"
    assert h.membership(restored) == [["site-0", "site-1"]] * ROUNDS
    resumed = h.events(server2, "resume.loaded")
    assert resumed and resumed[0]["completed_rounds"] == stopped_at
    # The backup itself is untouched by the resumed run (it stays restorable).
    backup_meta = json.loads((h.ckpt_dir(backup, stopped_at) / "meta.json").read_text())
    assert backup_meta["completed_rounds"] == stopped_at
    assert not h.ckpt_dir(backup, ROUNDS).exists()

    row.rounds_lost = h.rounds_lost(restored, ROUNDS)
    equal = h.master_bytes(restored, ROUNDS) == clean.master(ROUNDS)
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    fault_report.figure(
        f"backup/restore: stopped after round {stopped_at} of {ROUNDS}, state copied "
        f"with cp -a ({sum(map(len, _tree(backup).values()))} B), resumed on a new path"
    )
    row.survived = True


def test_older_checkpoint_copied_live_restores_after_sites_roll_back(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("server state lost; restored from an older live-copied checkpoint")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    backup = tmp_path / "backup"
    try:
        server = lab.start_server()
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        b = lab.start_site("site-1")
        live = [a, b, server]
        h.wait_for(h.ckpt_dir(lab.state, 1).exists, 60, "checkpoint 1", live)
        # While it runs: a checkpoint directory is complete once renamed into place and
        # never written again; the round log is appended to, and the restored server
        # drops rows past its checkpoint.
        (backup / "checkpoints").mkdir(parents=True)
        _copy(h.ckpt_dir(lab.state, 1), backup / "checkpoints" / "round-000001")
        _copy(lab.state / "rounds.jsonl", backup / "rounds.jsonl")
        h.wait_for(h.ckpt_dir(lab.state, 3).exists, 60, "checkpoint 3", live)
        h.sigkill(server)  # the disk is lost with it
        row.injected = 1
        shutil.rmtree(lab.state)

        # The sites finished rounds the restored server has not: roll them back.
        for site in (a, b):
            site.popen.send_signal(signal.SIGTERM)
            assert site.wait(timeout=120) == exitcodes.INTERRUPTED, site.tail(60)
        progress = [json.loads((tmp_path / s / "site.json").read_text()) for s in SITES]
        assert min(p["last_round"] for p in progress) >= 2, progress
        for s in SITES:
            (tmp_path / s / "site.json").unlink()

        restored = tmp_path / "restored"
        _copy(backup, restored)
        lab.state = restored
        server2 = lab.start_server()
        sites = [lab.start_site(s) for s in SITES]
        h.finish([*sites, server2])
    finally:
        lab.close()

    assert h.events(server2, "resume.loaded")[0]["completed_rounds"] == 1
    assert h.membership(restored) == [["site-0", "site-1"]] * ROUNDS
    row.rounds_lost = h.rounds_lost(restored, ROUNDS)
    equal = h.master_bytes(restored, ROUNDS) == clean.master(ROUNDS)
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True
