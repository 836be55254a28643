"""The server stops with every upload of the last round committed and the round not
checkpointed; restarted, it completes the round from its spool before any site is back.
The sites still hear that the experiment is done and exit 0 (not 5, which systemd would
restart for ever), and so do sites that come back to the completed state directory."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from dvla.common import exitcodes
from tests.faults import harness as h

pytestmark = pytest.mark.loopback
ROUNDS = 2


def _records(state: Path, round: int) -> int:
    return len(list((state / "uploads" / f"round-{round:06d}").glob("*.delta.json")))


def test_a_server_restarted_into_its_last_round_tells_the_sites_it_is_done(
    tmp_path: Path, procs: list, clean, fault_report
) -> None:
    row = fault_report.row("server stops before closing the last round; restart completes it")
    lab = h.Lab(tmp_path, procs, h.config(tmp_path, ROUNDS))
    try:
        # The last round's checkpoint fails every try: the server stops (exit 6) with
        # both of that round's uploads committed in its spool and the round not on disk,
        # where a SIGKILL before the round closes leaves it too.
        server = lab.start_server(env={"DVLA_FAULT_CHECKPOINT_WRITE": str(ROUNDS)})
        a = lab.start_site("site-0")
        h.wait_for(lambda: h.ckpt_dir(lab.state, 0).exists(), 60, "initial global", procs)
        b = lab.start_site("site-1")
        assert server.wait(timeout=120) == exitcodes.CHECKPOINT_FAILED, server.tail()
        row.injected = 1
        assert _records(lab.state, ROUNDS) == 2
        assert not h.ckpt_dir(lab.state, ROUNDS).exists()
        assert a.alive() and b.alive()  # riding out the stopped server

        t0 = time.monotonic()
        server2 = lab.start_server()
        h.finish([a, b, server2], timeout_s=90)
        done_s = time.monotonic() - t0
        # The restart completed the round from the spool alone (both uploads carried),
        # then waited for the sites the state directory names to hear "done".
        opened = h.events(server2, "round.opened")
        assert [(e["round"], e["carried"]) for e in opened] == [(ROUNDS, ["site-0", "site-1"])]
        assert h.events(server2, "experiment.done_untold") == []
        for site in (a, b):
            assert [e["completed_rounds"] for e in h.events(site, "experiment.done")] == [ROUNDS]

        # Sites that come back to the completed state directory are told "done" too.
        server3 = lab.start_server()
        again = [lab.start_site("site-0"), lab.start_site("site-1")]
        h.finish([*again, server3], timeout_s=90)
        for site in again:
            assert [e["completed_rounds"] for e in h.events(site, "experiment.done")] == [ROUNDS]
        assert h.events(server3, "round.opened") == []
    finally:
        lab.close()
    equal = h.master_bytes(lab.state, ROUNDS) == clean.master(ROUNDS)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "none"
    row.equal_clean = "yes" if equal else "no"
    assert equal and row.rounds_lost == 0
    fault_report.figure(
        f"server restarted into its last round: sites told done, all exited 0, "
        f"{done_s:.2f} s after the restart"
    )
    row.survived = True
