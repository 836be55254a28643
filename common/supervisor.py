"""The processes a run starts: named children, each with its log file, waited for (a ready
file, a TCP port, any condition) while their liveness is watched, and stopped with their
whole trees by PID, last started first.

``decent-vla run`` (dvla-server and its sites, or a runtime's launch), Flower's and
NVFlare's launches and bench/flower_runtime.py start their daemons through one of these.
Stopping goes through ``stop_tree`` (common/procs.py), so the processes a child starts in
sessions of their own (Flower's SuperExec and apps, NVFlare's jobs) go with it.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
import structlog

from dvla.common.procs import stop_tree
from dvla.common.readyfile import wait_ready_file

log = structlog.get_logger("dvla.supervisor")


class ChildExited(RuntimeError):
    """A child ended while it was waited on or checked."""

    def __init__(self, child: Child, label: str = "") -> None:
        who = f"{label}'s {child.name}" if label else child.name
        super().__init__(f"{who} exited with code {child.returncode}")
        self.child = child


@dataclass
class Child:
    """One started process: its log, its ready file and, once read, that file's fields."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    ready_file: Path | None = None
    ready: dict[str, Any] = field(default_factory=dict)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """Its exit code once it has exited (and is reaped), None while it runs."""
        return self.popen.poll()

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float | None = None) -> int:
        return self.popen.wait(timeout=timeout)

    def wait_ready(self, timeout_s: float) -> dict[str, Any]:
        """Its ready file's fields once it has written them; RuntimeError if it exits
        first, TimeoutError after ``timeout_s``."""
        if self.ready_file is None:
            raise ValueError(f"{self.name} was started without a ready file")
        self.ready = wait_ready_file(self.ready_file, timeout_s, alive=self.alive)
        return self.ready

    def tail(self, n: int = 15) -> str:
        """The last ``n`` lines of its log ("" while there is none)."""
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """True once something accepts a TCP connection on ``host:port``."""
    with contextlib.suppress(OSError):
        socket.create_connection((host, port), timeout=1).close()
        return True
    return False


class Supervisor:
    """Children logging to ``logs/PREFIX{name}.log`` (appended to, so a resumed run keeps
    what came before, unless ``append`` is False); ``label`` names the system in the
    errors ("NVFlare's server exited ..."), ``events`` the prefix of the structlog events
    it writes (``EVENTS.started``, ``.killed``, ``.stopped``; none when None)."""

    def __init__(
        self,
        logs: Path,
        *,
        prefix: str = "",
        label: str = "",
        events: str | None = None,
        grace_s: float = 20.0,
        append: bool = True,
    ) -> None:
        self.logs, self.prefix, self.label, self.events = logs, prefix, label, events
        self.grace_s, self.append = grace_s, append
        self.children: list[Child] = []  # in start order

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    def __getitem__(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        started = ", ".join(c.name for c in self.children) or "none"
        raise KeyError(f"no child named {name!r}; started: {started}")

    def spawn(
        self,
        name: str,
        argv: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
        session: bool = True,
        ready_file: Path | None = None,
    ) -> Child:
        """Start ``argv`` with stdin from /dev/null and stdout and stderr to its log; in a
        session of its own unless ``session`` is False. A ``ready_file`` left by an earlier
        start is removed first, so the wait reads this start's."""
        if any(c.name == name for c in self.children):
            raise ValueError(f"a child named {name!r} is already started; names are unique")
        if ready_file is not None:
            ready_file.unlink(missing_ok=True)
        path = self.logs / f"{self.prefix}{name}.log"
        with open(path, "ab" if self.append else "wb") as f:  # the child holds its own copy
            p = subprocess.Popen(
                list(argv),
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=cwd,
                start_new_session=session,
            )
        child = Child(name, p, path, ready_file)
        self.children.append(child)
        if self.events is not None:
            log.info(f"{self.events}.started", process=name, pid=p.pid)
        return child

    def exited(self) -> Child | None:
        """The first child, in start order, that has exited."""
        return next((c for c in self.children if not c.alive()), None)

    def check(self) -> None:
        """ChildExited if any child has exited."""
        gone = self.exited()
        if gone is not None:
            raise ChildExited(gone, self.label)

    def wait_for(
        self, what: str, ready: Callable[[], bool], timeout_s: float, poll_s: float = 0.2
    ) -> None:
        """Poll ``ready`` (an OSError counts as not yet) until it holds; ChildExited if a
        child exits first, TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.check()
            with contextlib.suppress(OSError):
                if ready():
                    return
            time.sleep(poll_s)  # a port or a peer's state: nothing to wait on but polling
        raise TimeoutError(f"{what} did not happen in {timeout_s} s")

    def wait_port(self, port: int, timeout_s: float, host: str = "127.0.0.1") -> None:
        """``wait_for`` a listener on ``host:port``."""
        self.wait_for(f"a listener on {host}:{port}", lambda: listening(port, host), timeout_s)

    def stop(
        self,
        names: Iterable[str] | None = None,
        grace_s: float | None = None,
        at_once: bool = False,
    ) -> list[psutil.Process]:
        """Stop the trees of ``names`` in that order (default: every child, last started
        first), each after the one before it is gone; ``at_once``: SIGTERM all, then one
        grace for all. The processes that had to be killed."""
        chosen = [self[n] for n in names] if names is not None else self.children[::-1]
        grace = self.grace_s if grace_s is None else grace_s
        killed: list[psutil.Process] = []
        for batch in [chosen] if at_once else [[c] for c in chosen]:
            if not batch:
                continue
            gone = stop_tree([c.popen for c in batch], grace)
            killed += gone
            self._stopped(batch, gone)
        return killed

    def _stopped(self, batch: list[Child], killed: list[psutil.Process]) -> None:
        if self.events is None:
            return
        if killed:
            names = " ".join(c.name for c in batch)
            log.warning(f"{self.events}.killed", process=names, pids=[k.pid for k in killed])
        for c in batch:
            log.info(f"{self.events}.stopped", process=c.name, pid=c.pid, code=c.returncode)
