"""Backing up and restoring a server's state, as docs/operators.md tells an operator to:
stop the server with SIGTERM (exit 3), copy its state directory with `cp -a`, lose the
original, restore the copy on another path and start the server there. The sites ride
out the outage, and the experiment ends bit-identical to the clean run."""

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
