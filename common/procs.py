"""Stopping the process trees a run started, by PID: SIGTERM, a grace, SIGKILL what is left.

Flower's SuperLink and SuperNodes and NVFlare's server, clients and simulator start
processes of their own, some in sessions of their own (a signal to the root's process
group misses them) and some that outlive their parent (re-parented, so a walk down from
the root once it has exited misses them). So the tree is taken before any signal: the
root, its descendants, and the members of the process group the root leads (a root
started with ``start_new_session``). psutil signals only the process it saw: it checks
the start time first, so a PID the kernel gave to another process is left alone.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from collections.abc import Iterable
from typing import Any

import psutil

Root = subprocess.Popen[Any] | int
_POLL_S = 0.05  # how often the wait looks again; psutil offers no wait on non-children


def tree(root: Root) -> list[psutil.Process]:
    """The root (while it runs), its descendants and the members of the group it leads."""
    pid = root if isinstance(root, int) else root.pid
    found: dict[int, psutil.Process] = {}
    running = not isinstance(root, subprocess.Popen) or root.poll() is None
    if running:  # an exited root's PID may be another process's by now
        with contextlib.suppress(psutil.Error):
            top = psutil.Process(pid)
            found = {p.pid: p for p in [top, *top.children(recursive=True)]}
    for p in _group(pid):  # the group outlives its leader: found by its id, not by parent
        found.setdefault(p.pid, p)
    return list(found.values())


def _group(pgid: int) -> list[psutil.Process]:
    out = []
    for p in psutil.process_iter():
        with contextlib.suppress(OSError, psutil.Error):
            if p.pid != pgid and os.getpgid(p.pid) == pgid:
                out.append(p)
    return out


def _running(p: psutil.Process) -> bool:
    """False once it has exited: gone, or a zombie with no thread left (only its parent's
    reaping is left). A process whose main thread ended while others run shows as a
    zombie too, and is running: NVFlare's POC client is one once its job is over."""
    try:
        if not p.is_running():
            return False
        return p.status() != psutil.STATUS_ZOMBIE or p.num_threads() > 1
    except psutil.NoSuchProcess:
        return False
    except psutil.Error:
        return True  # it is there, though we may not look at it


def _wait(
    procs: list[psutil.Process], popens: list[subprocess.Popen[Any]], grace_s: float
) -> list[psutil.Process]:
    """Those of ``procs`` still running after ``grace_s`` (at once when none is)."""
    ours = {p.pid: p for p in popens}  # for our own children waitpid says it exactly
    deadline = time.monotonic() + grace_s
    while True:
        left = [p for p in procs if (ours[p.pid].poll() is None if p.pid in ours else _running(p))]
        if not left or time.monotonic() >= deadline:
            return left
        time.sleep(_POLL_S)


def stop_tree(roots: Iterable[Root], grace_s: float) -> list[psutil.Process]:
    """SIGTERM every process of the roots' trees, wait up to ``grace_s`` for all of them,
    SIGKILL those left (and group members started meanwhile) and wait for them as long
    again. The processes that had to be killed; a ``Popen`` root is reaped either way."""
    roots = list(roots)
    popens = [r for r in roots if isinstance(r, subprocess.Popen)]
    me = os.getpid()  # a tree taken from an ancestor of ours would hold us too
    procs = list({p.pid: p for r in roots for p in tree(r) if p.pid != me}.values())
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.terminate()
    left = _wait(procs, popens, grace_s)
    if not left:
        return []
    late = [p for r in roots for p in _group(r if isinstance(r, int) else r.pid)]
    for p in left:
        with contextlib.suppress(psutil.Error):
            late += p.children(recursive=True)
    killed = list({p.pid: p for p in [*left, *late] if p.pid != me and _running(p)}.values())
    for p in killed:
        with contextlib.suppress(psutil.Error):
            p.kill()
    _wait(killed, popens, grace_s)
    return killed
