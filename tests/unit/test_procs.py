"""common/procs.py on real processes: a root that starts a grandchild, each of which must
be gone after stop_tree, whether it ends on SIGTERM, ignores it, sits in a session of its
own, or outlived the root that started it."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest

from dvla.common.procs import stop_tree

# argv: ready-file, ignore SIGTERM (1/0), the grandchild in its own session (1/0), the
# root exits once the grandchild is started (1/0). Each process writes its PID to its
# ready file (the grandchild to ready-file + "c") once its SIGTERM disposition is set.
TREE = """\
import os, signal, subprocess, sys, time
ready, ignore, session, leave = sys.argv[1], *(a == "1" for a in sys.argv[2:5])
if ignore:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
if len(sys.argv) > 5:  # the grandchild
    leave = False
else:
    args = [sys.executable, __file__, ready + "c", sys.argv[2], "0", "0", "child"]
    subprocess.Popen(args, start_new_session=session)
with open(ready + ".tmp", "w") as f:
    f.write(str(os.getpid()))
os.replace(ready + ".tmp", ready)
if not leave:
    time.sleep(600)
"""
DEADLINE_S = 60.0  # python's start on a loaded 2-core machine
Start = Callable[..., tuple[subprocess.Popen[bytes], int, int]]


@pytest.fixture
def start(tmp_path: Path) -> Iterator[Start]:
    """Starts a tree; returns its root and the PIDs of root and grandchild once both are
    ready. Whatever is left at the end is killed, so a failing test leaves no sleepers."""
    script = tmp_path / "tree.py"
    script.write_text(TREE)
    seen: list[psutil.Process] = []

    def run(
        *, ignore: bool = False, session: bool = False, leave: bool = False, leader: bool = True
    ) -> tuple[subprocess.Popen[bytes], int, int]:
        ready = tmp_path / f"tree-{len(seen)}"
        flags = ["1" if x else "0" for x in (ignore, session, leave)]
        argv = [sys.executable, str(script), str(ready), *flags]
        root = subprocess.Popen(argv, start_new_session=leader)
        pids = [_read_pid(ready, root), _read_pid(Path(f"{ready}c"), root)]
        for pid in pids:
            with contextlib.suppress(psutil.NoSuchProcess):
                seen.append(psutil.Process(pid))
        return root, pids[0], pids[1]

    yield run
    for p in seen:
        with contextlib.suppress(psutil.NoSuchProcess):
            p.kill()


def _read_pid(path: Path, root: subprocess.Popen[bytes]) -> int:
    deadline = time.monotonic() + DEADLINE_S
    while not path.exists():
        if time.monotonic() > deadline:
            raise AssertionError(f"{path.name} not written in {DEADLINE_S} s")
        if root.poll() not in (None, 0):
            raise AssertionError(f"the tree's root exited with {root.returncode}")
        time.sleep(0.02)  # polling the ready file
    return int(path.read_text())


def _gone(pid: int, within_s: float = 10.0) -> bool:
    """True once ``pid`` has exited (a zombie waiting for its reaper has)."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)


def test_a_tree_that_ends_on_sigterm_is_stopped_with_nothing_killed(start: Start) -> None:
    """The grandchild sits in a session of its own: a signal to the root's group misses
    it, the walk down the tree does not."""
    root, pid, child = start(session=True)
    assert stop_tree([root], grace_s=30) == []
    assert root.returncode == -signal.SIGTERM  # reaped by stop_tree
    assert _gone(pid) and _gone(child)


def test_processes_that_ignore_sigterm_are_killed_after_the_grace(start: Start) -> None:
    root, pid, child = start(ignore=True)
    t0 = time.monotonic()
    killed = stop_tree([root], grace_s=0.5)
    assert {p.pid for p in killed} == {pid, child}
    assert time.monotonic() - t0 >= 0.5
    assert root.returncode == -signal.SIGKILL
    assert _gone(pid) and _gone(child)


def test_a_group_member_that_outlived_its_root_is_stopped(start: Start) -> None:
    """The root exited before the stop: its grandchild, re-parented, is found by the
    process group the root led."""
    root, _, child = start(ignore=True, leave=True)
    assert root.wait(timeout=DEADLINE_S) == 0
    killed = stop_tree([root], grace_s=0.5)
    assert [p.pid for p in killed] == [child]
    assert _gone(child)


def test_trees_given_by_pid_outside_a_session_of_their_own(start: Start) -> None:
    """bench/peer_flower.py's case: roots that share the caller's process group, given
    as PIDs; the caller's group is left alone and the caller reaps its own child."""
    trees = [start(leader=False), start(leader=False, ignore=True)]
    killed = stop_tree([pid for _, pid, _ in trees], grace_s=0.5)
    assert {p.pid for p in killed} == {trees[1][1], trees[1][2]}
    assert all(_gone(pid) and _gone(child) for _, pid, child in trees)
    assert [root.wait(timeout=DEADLINE_S) for root, _, _ in trees] == [
        -signal.SIGTERM,
        -signal.SIGKILL,
    ]
    assert psutil.Process().is_running()


def test_a_root_whose_main_thread_ended_is_waited_for_and_reaped() -> None:
    """A process whose main thread has ended while another runs shows as a zombie, yet
    runs (NVFlare's POC client once its job is over): it is stopped, not taken for gone."""
    code = (
        "import ctypes, threading, time\n"
        "threading.Thread(target=time.sleep, args=(600,)).start()\n"
        "ctypes.CDLL(None).pthread_exit(None)\n"
    )
    root = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + DEADLINE_S
        while psutil.Process(root.pid).status() != psutil.STATUS_ZOMBIE:
            assert time.monotonic() < deadline, "the main thread did not end"
            time.sleep(0.02)  # polling for the main thread's end
        assert stop_tree([root], grace_s=30) == []
        assert root.returncode == -signal.SIGTERM
    finally:
        if root.poll() is None:
            root.kill()
            root.wait()
