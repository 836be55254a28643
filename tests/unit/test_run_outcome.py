"""`decent-vla run`'s exit code follows the child that ended the run, in one line.

Every site exiting 2 (a backbone missing from each site's cache) used to end the run with
the server's SIGTERM death, 241 after ``sys.exit`` (or 3), and a tail of JSON log lines
per site. The rule (experiment/outcome.py) is checked on its own, then through
``Launcher.watch`` with real processes standing in for the daemons (a "server" that dies
of the launcher's SIGTERM, "sites" that print their one line and exit).
"""

from __future__ import annotations

import io
import signal
import sys
from pathlib import Path

import pytest

from dvla.common import exitcodes
from dvla.common.config import load_config
from dvla.common.supervisor import Child, Supervisor
from dvla.experiment.launcher import Launcher
from dvla.experiment.outcome import Ended, SiteFailures, child_code, error_line, run_exit
from dvla.experiment.plan import make_plan
from dvla.experiment.progress import Progress

ROOT = Path(__file__).resolve().parents[2]
BACKBONE = (
    "dvla-client: the VLM backbone HuggingFaceTB/SmolVLM2-500M-Video-Instruct is not in the "
    "hub cache and HF_HUB_OFFLINE is set; run `decent-vla fetch EXPERIMENT.yaml`"
)
REFUSED = "dvla-client: refused by the server: initial_mismatch: t000 differs"
EVENT = '{"event": "site.starting", "level": "info"}'


def _ended(name: str, rc: int, line: str = "dvla-client: x") -> Ended:
    return Ended(name, rc, line)


@pytest.mark.parametrize(
    ("returncode", "code"),
    [(0, 0), (2, 2), (3, 3), (4, 4), (5, 5), (6, 6), (1, 1), (7, 1), (241, 1), (-15, 1), (-9, 1)],
)
def test_a_child_s_code_passes_through_or_is_unexpected(returncode: int, code: int) -> None:
    assert child_code(returncode) == code


def test_the_run_follows_the_child_that_ended_it() -> None:
    killed = _ended("server", -signal.SIGTERM, "dvla-server: x")
    first, second = _ended("site-0", 2, BACKBONE), _ended("site-1", 4, REFUSED)
    # Every site failed; the server the launcher stopped died of SIGTERM (the 241 case).
    assert run_exit(killed, [first, second], True) == (
        2,
        f"every site failed; site-0 exited with code 2: {BACKBONE}",
    )
    assert run_exit(_ended("server", 3), [second, first], True)[0] == 4  # the first to fail
    # The federation completed without one site: the run completed.
    assert run_exit(_ended("server", 0), [second], False) == (0, "")
    full = _ended("server", 6, "dvla-server: checkpoint of round 3 failed: disk full")
    assert run_exit(full, [second], False) == (
        6,
        "server exited with code 6: dvla-server: checkpoint of round 3 failed: disk full",
    )
    assert run_exit(_ended("flower", -9, "Killed"), [], False) == (
        1,
        "flower was killed by signal 9: Killed",
    )


def test_the_child_s_line_is_its_own_error() -> None:
    log = "\n".join([EVENT, BACKBONE, '{"event": "metrics.written"}', ""])
    assert error_line(log) == BACKBONE
    traceback = "Traceback (most recent call last):\n  File x\nKeyError: 'observation.state'\n"
    assert error_line(EVENT + "\n" + traceback) == "KeyError: 'observation.state'"
    assert error_line("") == "(its log is empty)"
    assert len(error_line("dvla-client: " + "a" * 5000)) == 400


def test_a_runtime_launch_s_line_is_its_own_error(tmp_path: Path) -> None:
    """A runtime's launch process (runtimes/flower/launch.py) names its line by the
    runtime, its child's name: found past the runtime's own output that follows it."""
    full = (
        "flower: the federation stopped: the disk of the state directory RUN/server is full "
        "(No space left on device); what is on disk is intact: free space and restart"
    )
    log = tmp_path / "flower.log"
    log.write_text("\n".join([EVENT, full, '{"event": "flower.stopped"}', "INFO : Ray down"]))
    ended = Ended.of("flower", exitcodes.CHECKPOINT_FAILED, log)
    assert ended.describe() == f"flower exited with code 6: {full}"
    assert error_line(log.read_text()) == "INFO : Ray down"  # no name: its last line
    # Another child's name is not a runtime's: a site's log keeps its own line.
    assert error_line(f"{BACKBONE}\n{full}\n", "site-0") == BACKBONE


def _spawn(sup: Supervisor, name: str, code: str) -> Child:
    return sup.spawn(name, [sys.executable, "-c", code])


def _exits(line: str, rc: int) -> str:
    return f"import sys; print({EVENT!r}); print({line!r}, file=sys.stderr); sys.exit({rc})"


def test_every_site_exiting_2_ends_the_run_with_2_in_one_line(tmp_path: Path) -> None:
    exp = load_config(ROOT / "configs" / "tests" / "numpy_2sites.yaml")
    (tmp_path / "logs").mkdir()
    launcher = Launcher(exp, tmp_path, make_plan(exp, with_payload=False), "127.0.0.1:0")
    # Dies of the launcher's SIGTERM, as a server does before its handler is installed.
    launcher.server = _spawn(launcher.children, "server", "import signal; signal.pause()")
    site0 = _spawn(launcher.children, "site-0", _exits(BACKBONE, 2))
    site0.wait(timeout=60)  # site-0 fails first
    launcher.sites = [site0, _spawn(launcher.children, "site-1", _exits(REFUSED, 4))]
    screen = io.StringIO()
    try:
        code, why = launcher.watch(Progress(exp, tmp_path, stream=screen))
    finally:
        launcher.stop_all()
    assert launcher.server.returncode == -signal.SIGTERM  # 241 once through sys.exit
    assert (code, why) == (2, f"every site failed; site-0 exited with code 2: {BACKBONE}")
    assert screen.getvalue() == ""  # no log tails, no per-site note: the run's one line


def test_a_run_that_completes_without_a_site_notes_it_once(tmp_path: Path) -> None:
    exp = load_config(ROOT / "configs" / "tests" / "numpy_2sites.yaml")
    (tmp_path / "logs").mkdir()
    launcher = Launcher(exp, tmp_path, make_plan(exp, with_payload=False), "127.0.0.1:0")
    site1 = _spawn(launcher.children, "site-1", _exits(REFUSED, 4))
    site1.wait(timeout=60)
    site0 = _spawn(launcher.children, "site-0", "pass")
    site0.wait(timeout=60)
    launcher.sites = [site0, site1]
    launcher.server = _spawn(launcher.children, "server", "pass")  # the rounds completed
    screen = io.StringIO()
    try:
        assert launcher.watch(Progress(exp, tmp_path, stream=screen)) == (0, "")
    finally:
        launcher.stop_all()
    assert screen.getvalue() == f"site-1 exited with code 4: {REFUSED}\n"


def test_a_site_s_failure_is_noted_once_after_the_hold(tmp_path: Path) -> None:
    with Supervisor(tmp_path) as sup:
        site = _spawn(sup, "site-1", _exits(REFUSED, exitcodes.REFUSED))
        site.wait(timeout=60)
        failed = SiteFailures(hold_s=10.0)
        failed.poll([site], now=100.0)
        failed.poll([site], now=101.0)  # recorded once
        assert failed.due(109.0) == []
        assert [e.describe() for e in failed.due(110.0)] == [
            f"site-1 exited with code 4: {REFUSED}"
        ]
        assert failed.due(200.0) == []
        assert [e.name for e in failed.ended] == ["site-1"]
