"""common/supervisor.py on real processes: children with their logs, environment and
working directory, waits on a ready file or a port that end early when a child exits,
and stops that take each child's tree (a grandchild in a session of its own included)
in reverse start order."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import structlog
from structlog.testing import LogCapture

from dvla.common import supervisor
from dvla.common.supervisor import ChildExited, Supervisor, listening

DEADLINE_S = 60.0  # python's start on a loaded 2-core machine

# argv: name, order file, ignore SIGTERM (1/0). Starts a grandchild in a session of its
# own; each writes its PID (to NAME.pid, NAME.grand) once its SIGTERM disposition is set.
# On SIGTERM the child appends its name to the order file and exits 0, the grandchild
# just ends; with ignore both ignore it.
DAEMON = """\
import os, signal, subprocess, sys, time
name, order, ignore = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
def ready(path):
    with open(path + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(path + ".tmp", path)
def on_term(*_):
    with open(order, "a") as f:
        f.write(name + "\\n")
    sys.exit(0)
if len(sys.argv) > 4:  # the grandchild
    signal.signal(signal.SIGTERM, signal.SIG_IGN if ignore else signal.SIG_DFL)
    ready(sys.argv[4])
    time.sleep(600)
signal.signal(signal.SIGTERM, signal.SIG_IGN if ignore else on_term)
args = [sys.executable, __file__, *sys.argv[1:4], name + ".grand"]
subprocess.Popen(args, start_new_session=True)
ready(name + ".pid")
time.sleep(600)
"""


@contextlib.contextmanager
def _events(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[dict[str, object]]]:
    """The supervisor's events at every level, whatever an earlier test configured
    structlog to (a cached logger filtering at warning ignores structlog's capture_logs)."""
    cap = LogCapture()
    logger = structlog.wrap_logger(
        None, processors=[cap], wrapper_class=structlog.make_filtering_bound_logger(0)
    )
    with monkeypatch.context() as m:
        m.setattr(supervisor, "log", logger)
        yield cap.entries


@pytest.fixture
def sup(tmp_path: Path) -> Iterator[Supervisor]:
    """A supervisor logging under tmp_path; whatever a failing test leaves is killed."""
    s = Supervisor(tmp_path, grace_s=30)
    yield s
    s.stop(grace_s=1)


def _py(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def _pids(base: Path, sup: Supervisor) -> tuple[int, int]:
    """A DAEMON child's PID and its grandchild's, once both are written (a child that
    exits first ends the wait)."""
    files = [Path(f"{base}.pid"), Path(f"{base}.grand")]
    sup.wait_for(f"{base.name} ready", lambda: all(f.exists() for f in files), DEADLINE_S, 0.02)
    return int(files[0].read_text()), int(files[1].read_text())


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _daemons(sup: Supervisor, tmp_path: Path, *ignore: bool) -> list[tuple[int, int]]:
    script = tmp_path / "daemon.py"
    script.write_text(DAEMON)
    order = tmp_path / "order"
    for k, ign in enumerate(ignore):
        argv = [sys.executable, str(script), f"d{k}", str(order), "1" if ign else "0"]
        sup.spawn(f"d{k}", argv, cwd=tmp_path)
    return [_pids(tmp_path / f"d{k}", sup) for k in range(len(ignore))]


def test_a_child_runs_with_its_log_env_and_cwd(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    sup = Supervisor(tmp_path / "logs")
    code = "import os, sys; print('a'); print(os.environ['X'], os.getcwd()); sys.exit(3)"
    env = dict(os.environ, X="from-env")
    c = sup.spawn("one", _py(code), env=env, cwd=tmp_path, session=False)
    assert c.wait(timeout=DEADLINE_S) == 3
    assert c.returncode == 3 and not c.alive()
    assert c.log_path == tmp_path / "logs" / "one.log"
    assert c.tail(1) == f"from-env {tmp_path}"
    assert c.tail() == f"a\nfrom-env {tmp_path}"
    assert sup["one"] is c and sup.exited() is c


def test_logs_are_appended_unless_told_otherwise(tmp_path: Path) -> None:
    (tmp_path / "x.log").write_text("before\n")
    again = Supervisor(tmp_path, prefix="", append=True)
    again.spawn("x", _py("print('after')")).wait(timeout=DEADLINE_S)
    assert (tmp_path / "x.log").read_text() == "before\nafter\n"
    fresh = Supervisor(tmp_path, prefix="p-", append=False)
    (tmp_path / "p-x.log").write_text("before\n")
    fresh.spawn("x", _py("print('after')")).wait(timeout=DEADLINE_S)
    assert (tmp_path / "p-x.log").read_text() == "after\n"


def test_a_child_is_in_a_session_of_its_own_unless_told_otherwise(sup: Supervisor) -> None:
    code = "import os; print(os.getsid(0))"
    own, shared = sup.spawn("own", _py(code)), sup.spawn("shared", _py(code), session=False)
    assert own.wait(timeout=DEADLINE_S) == 0 and shared.wait(timeout=DEADLINE_S) == 0
    assert int(own.tail()) == own.pid
    assert int(shared.tail()) == os.getsid(0)


def test_names_are_unique_and_an_unknown_one_is_named(sup: Supervisor) -> None:
    sup.spawn("a", _py("pass")).wait(timeout=DEADLINE_S)
    with pytest.raises(ValueError, match="'a' is already started"):
        sup.spawn("a", _py("pass"))
    with pytest.raises(KeyError, match="no child named 'b'; started: a"):
        sup.stop(["b"])


def test_the_ready_file_is_waited_for_and_a_stale_one_removed(
    sup: Supervisor, tmp_path: Path
) -> None:
    ready = tmp_path / "r.json"
    ready.write_text('{"stale": true}')  # an earlier start's: must not be read
    code = (
        "import json, os, sys\n"
        "p = sys.argv[1]\n"
        "open(p + '.tmp', 'w').write(json.dumps({'port': 1234}))\n"
        "os.replace(p + '.tmp', p)\n"
        "import time; time.sleep(600)\n"
    )
    c = sup.spawn("r", [*_py(code), str(ready)], ready_file=ready)
    assert c.wait_ready(DEADLINE_S) == {"port": 1234} == c.ready
    assert c.alive()


def test_a_child_that_exits_before_its_ready_file_ends_the_wait(
    sup: Supervisor, tmp_path: Path
) -> None:
    c = sup.spawn("r", _py("import sys; sys.exit(2)"), ready_file=tmp_path / "never.json")
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="exited before writing its ready file"):
        c.wait_ready(DEADLINE_S)
    assert time.monotonic() - t0 < DEADLINE_S
    with pytest.raises(ValueError, match="without a ready file"):
        sup.spawn("no-file", _py("pass")).wait_ready(1)


def test_a_port_is_waited_for(sup: Supervisor, tmp_path: Path) -> None:
    """The child binds only once told to (a file appears): until then the wait runs out."""
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    go = tmp_path / "go"
    code = (
        "import os, socket, sys, time\n"
        "while not os.path.exists(sys.argv[1]):\n"
        "    time.sleep(0.02)\n"
        "s = socket.create_server(('127.0.0.1', int(sys.argv[2])))\n"
        "time.sleep(600)\n"
    )
    sup.spawn("listener", [*_py(code), str(go), str(port)])
    assert not listening(port)
    with pytest.raises(TimeoutError, match=f"a listener on 127.0.0.1:{port} did not happen"):
        sup.wait_port(port, 0.3)
    go.touch()
    sup.wait_port(port, DEADLINE_S)
    assert listening(port)


def test_a_wait_ends_when_any_child_exits(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path, label="Sys")
    sup.spawn("steady", _py("import time; time.sleep(600)"))
    sup.spawn("crashing", _py("import sys; sys.exit(7)"))
    try:
        with pytest.raises(ChildExited) as err:
            sup.wait_for("nothing", lambda: False, DEADLINE_S, poll_s=0.02)
        assert str(err.value) == "Sys's crashing exited with code 7"
        assert err.value.child is sup["crashing"]
        with pytest.raises(ChildExited, match="crashing exited with code 7"):
            sup.check()
    finally:
        sup.stop(grace_s=5)
    assert sup["steady"].returncode == -signal.SIGTERM


def test_stop_takes_each_tree_in_reverse_start_order(
    sup: Supervisor, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One tree at a time, last started first; each grandchild, in a session of its own,
    goes with its parent."""
    pids = _daemons(sup, tmp_path, False, False, False)
    with _events(monkeypatch) as events:
        sup.events = "test"
        assert sup.stop() == []
    assert (tmp_path / "order").read_text().split() == ["d2", "d1", "d0"]
    assert [c.returncode for c in sup.children] == [0, 0, 0]
    assert all(_gone(pid) and _gone(grand) for pid, grand in pids)
    stopped = [(e["event"], e["process"], e["code"]) for e in events]
    assert stopped == [("test.stopped", f"d{k}", 0) for k in (2, 1, 0)]


def test_stop_kills_what_ignores_sigterm_after_the_grace(
    sup: Supervisor, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``at_once``: SIGTERM to every tree, one grace for all, then SIGKILL."""
    pids = _daemons(sup, tmp_path, True, True)
    sup.events = "test"
    t0 = time.monotonic()
    with _events(monkeypatch) as events:
        killed = sup.stop(at_once=True, grace_s=0.5)
    assert 0.5 <= time.monotonic() - t0 < DEADLINE_S
    assert sorted(p.pid for p in killed) == sorted(pid for tree in pids for pid in tree)
    assert [c.returncode for c in sup.children] == [-signal.SIGKILL, -signal.SIGKILL]
    assert all(_gone(pid) and _gone(grand) for pid, grand in pids)
    assert events[0]["event"] == "test.killed" and events[0]["process"] == "d1 d0"
    assert sorted(events[0]["pids"]) == sorted(p.pid for p in killed)
    assert [(e["event"], e["process"]) for e in events[1:]] == [
        ("test.stopped", "d1"),
        ("test.stopped", "d0"),
    ]


def test_the_supervisor_stops_its_children_when_its_block_ends(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"), Supervisor(tmp_path, grace_s=30) as sup:
        pids = _daemons(sup, tmp_path, False)
        raise RuntimeError("boom")
    assert sup["d0"].returncode == 0
    assert _gone(pids[0][0]) and _gone(pids[0][1])
