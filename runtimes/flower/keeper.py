"""A site's keeper under Flower's deployment runtime: one process that holds its backend.

Flower 1.42 starts a ``flwr-clientapp`` process for every message a SuperNode receives and
that process exits after its one reply (``flwr.supernode.runtime.run_clientapp`` ends in
``flwr_exit``; the SuperExec launches a new one per task, and its warm executors exist
only for Kubernetes and other task types than ClientApps). A site whose backend lived in
that process rebuilt it every round: 23.3 s a tiny-SmolVLA round against 2.8 s locally,
and a reload of the whole model per round at paper scale.

So the first ClientApp of a run on a node starts a keeper (``python -m
dvla.runtimes.flower.keeper``) that holds the site's :class:`TaskSite` and answers the
tasks later ClientApps forward to it over a unix socket in the site's state directory,
``keeper-<run id>-<node id>.sock``. The keeper

- stays in the SuperNode's process group (Flower starts its SuperExec and ClientApps in
  it): whoever stops the SuperNode's tree by its group (``common/procs.py``) stops the
  keeper too, and a kill of the site's host takes it with the rest;
- exits when its SuperNode exits (a pidfd on it), after ``idle_s`` with no task, when a
  keeper of another run or node starts over the same state directory (one site, one
  backend), and after a task that raised (the next task starts a fresh keeper, as a
  fresh process per message would have);
- dies with its ClientApp's socket open when it crashes: the ClientApp reads the end of
  the stream and raises, so Flower replies with an error and the federation's rules for a
  failed site apply; it never waits on a keeper that is gone.

Frames on the socket: one byte of type, an 8-byte little-endian length, the payload.
A ClientApp sends ``H`` (JSON: run, node, site) then ``T`` (a ``tasks.pack`` blob) and
reads ``R`` (the reply, packed) or ``E`` (the error, UTF-8); ``S`` asks a keeper to stop.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import select
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import structlog

from dvla.runtimes.push import tasks as T

log = structlog.get_logger("dvla.client")

IDLE_S = 900.0  # a keeper with no task this long lets its backend go (node-config keeper-idle-s)
READY_TIMEOUT_S = 120.0  # the keeper's imports, on a loaded host; it builds nothing before ready
_HEAD = struct.Struct("<cQ")
_SUN_PATH_MAX = 100  # sockaddr_un holds 108 bytes; leave room for the NUL


class KeeperError(RuntimeError):
    """The site's keeper failed, exited or answered with an error: the task failed."""


def socket_path(state_dir: Path, run_id: int, node_id: int) -> Path:
    return Path(state_dir) / f"keeper-{int(run_id)}-{int(node_id)}.sock"


@contextlib.contextmanager
def _short(path: Path) -> Iterator[str]:
    """An address for ``path`` that fits a sockaddr_un: the path itself, or the same file
    through an open descriptor of its folder (state directories under pytest's or a
    cluster's scratch space run past 108 bytes)."""
    if len(os.fsencode(str(path))) <= _SUN_PATH_MAX or not Path("/proc/self/fd").is_dir():
        yield str(path)
        return
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        yield f"/proc/self/fd/{fd}/{path.name}"
    finally:
        os.close(fd)


def _send(sock: socket.socket, kind: bytes, payload: bytes) -> None:
    sock.sendall(_HEAD.pack(kind, len(payload)))
    if payload:  # a peer that closed on the head alone (a stop) is not written to again
        sock.sendall(payload)


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            return None
        got += k
    return bytes(buf)


def _recv(sock: socket.socket) -> tuple[bytes, bytes] | None:
    """One frame, or None where the peer closed before a whole one."""
    head = _recv_exact(sock, _HEAD.size)
    if head is None:
        return None
    kind, size = _HEAD.unpack(head)
    payload = _recv_exact(sock, size)
    return None if payload is None else (kind, payload)


# ------------------------------------------------------------------ the ClientApp's side
def _connect(path: Path) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        with _short(path) as addr:
            s.connect(addr)
    except (FileNotFoundError, ConnectionRefusedError):
        s.close()
        return None
    return s


def _supernode_pid() -> int:
    """The SuperNode this ClientApp runs under (its SuperExec's parent); the ClientApp's
    parent where none is found (a SuperExec started on its own)."""
    import psutil

    me = psutil.Process()
    for p in me.parents():
        with contextlib.suppress(psutil.Error):
            if any("flower-supernode" in part for part in p.cmdline()[:2]):
                return p.pid
    return os.getppid()


def _spawn(path: Path, settings: dict[str, Any], run_id: int, node_id: int) -> None:
    """Start the keeper and wait until it listens (its first line on stdout); raises
    KeeperError where it exits first or stays silent past READY_TIMEOUT_S."""
    argv = [sys.executable, "-m", "dvla.runtimes.flower.keeper"]
    argv += ["--state-dir", str(settings["state-dir"]), "--site-id", str(settings["site-id"])]
    argv += ["--run-id", str(run_id), "--node-id", str(node_id)]
    argv += [
        "--watch",
        str(_supernode_pid()),
        "--idle-s",
        str(settings.get("keeper-idle-s") or IDLE_S),
    ]
    if settings.get("data"):
        argv += ["--data", str(settings["data"])]
    # stderr is the SuperNode's (its log); stdout only says "ready". No new session: the
    # keeper goes with the SuperNode's process group.
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], READY_TIMEOUT_S)
    line = proc.stdout.readline() if ready else b""
    proc.stdout.close()
    if line.strip() != b"ready":
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        code = proc.wait()
        raise KeeperError(
            f"the keeper of {settings['site-id']} did not start (exit code {code}; "
            f"its log is the SuperNode's): nothing listens on {path}"
        )
    log.info("site.keeper_started", pid=proc.pid, socket=str(path))


def forward(task: T.Task, settings: dict[str, Any], run_id: int, node_id: int) -> T.Task:
    """The site's reply to ``task``, from the keeper of this run and node (started here
    when none listens). KeeperError when it fails or exits before it answers."""
    state_dir = Path(settings["state-dir"])
    state_dir.mkdir(parents=True, exist_ok=True)
    path = socket_path(state_dir, run_id, node_id)
    # Two ClientApps of one node must not both start a keeper.
    with open(state_dir / "keeper.lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        sock = _connect(path)
        if sock is None:
            _spawn(path, settings, run_id, node_id)
            sock = _connect(path)
        if sock is None:
            raise KeeperError(f"the keeper of {settings['site-id']} is not listening on {path}")
    with sock:
        head = {"run": int(run_id), "node": int(node_id), "site": str(settings["site-id"])}
        try:
            _send(sock, b"H", json.dumps(head).encode())
            _send(sock, b"T", T.pack(task))
            frame = _recv(sock)
        except OSError as err:  # it went while we sent
            raise KeeperError(f"the keeper of {head['site']} went mid-task: {err}") from err
    if frame is None:
        raise KeeperError(
            f"the keeper of {head['site']} exited before it answered the task "
            "(its log is the SuperNode's)"
        )
    kind, payload = frame
    if kind == b"E":
        raise KeeperError(f"the site failed in its keeper: {payload.decode(errors='replace')}")
    if kind != b"R":
        raise KeeperError(f"the keeper answered a frame of type {kind!r}; R or E are valid")
    return T.unpack(payload)


# ------------------------------------------------------------------ the keeper's side
class Keeper:
    """Holds one site's TaskSite and answers the tasks of one run on one node."""

    def __init__(
        self, state_dir: Path, site_id: str, run_id: int, node_id: int, data: str | None
    ) -> None:
        from dvla.runtimes.push.site import TaskSite

        self.state_dir, self.run_id, self.node_id = Path(state_dir), run_id, node_id
        self.site = TaskSite(site_id, self.state_dir, data=data)
        self.path = socket_path(self.state_dir, run_id, node_id)
        self.served = 0

    def head_error(self, head: dict[str, Any]) -> str | None:
        want = {"run": self.run_id, "node": self.node_id, "site": self.site.site_id}
        return None if head == want else f"this keeper serves {want}, the task is for {head}"

    def answer(self, conn: socket.socket) -> bool:
        """One connection's exchange; False when the keeper should exit afterwards."""
        frame = _recv(conn)
        if frame is None:
            return True  # a ClientApp that went before it sent
        if frame[0] == b"S":
            return False  # a keeper of another run or node took over this state directory
        wrong = self.head_error(json.loads(frame[1])) if frame[0] == b"H" else "no H frame first"
        task = _recv(conn) if wrong is None else None
        if wrong is None and task is None:
            return True  # the ClientApp went before its task came
        try:
            if wrong is not None or task is None or task[0] != b"T":
                raise ValueError(wrong or "a T frame (the task) must follow the H frame")
            reply = T.pack(self.site.handle(T.unpack(task[1])))
        except Exception as err:  # the site failed: said to the ClientApp, then gone
            log.exception("site.keeper_task_failed", tasks=self.served)
            with contextlib.suppress(OSError):
                _send(conn, b"E", f"{type(err).__name__}: {err}".encode())
            return False
        self.served += 1
        with contextlib.suppress(OSError):  # a ClientApp stopped meanwhile: the next one asks
            _send(conn, b"R", reply)
        return True

    def stop_others(self) -> None:
        """Keepers of other runs or nodes over this state directory: asked to go."""
        for other in self.state_dir.glob("keeper-*.sock"):
            if other == self.path:
                continue
            sock = _connect(other)
            if sock is None:
                with contextlib.suppress(OSError):
                    other.unlink()  # left by one that was killed
                continue
            with sock, contextlib.suppress(OSError):
                _send(sock, b"S", b"")
            log.info("site.keeper_replaced", socket=str(other))

    def serve(self, idle_s: float, ready: Any) -> str:
        """Until idle, stopped or failed; returns why it ended."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            with _short(self.path) as addr:
                srv.bind(addr)
            srv.listen(4)
            ready()
            self.stop_others()
            srv.settimeout(idle_s)
            while True:
                try:
                    conn, _ = srv.accept()
                except TimeoutError:
                    return "idle"
                with conn:
                    conn.settimeout(None)
                    if not self.answer(conn):
                        return "stopped or failed"
        finally:
            srv.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()


def _watch(pid: int) -> None:
    """Exit this process when ``pid`` (the SuperNode) exits, mid-task or not: the site's
    node is gone, and with it every task it could still answer."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        log.info("site.keeper_exited", reason="supernode exited", pid=pid)
        os._exit(0)
    except (OSError, AttributeError):  # no pidfd here: the idle timeout still ends it
        log.warning("site.keeper_unwatched", pid=pid)
        return

    def wait() -> None:
        select.select([fd], [], [])
        log.info("site.keeper_exited", reason="supernode exited", pid=pid)
        os._exit(0)

    threading.Thread(target=wait, name="keeper-watch", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    from dvla.common.logs import configure_logging

    p = argparse.ArgumentParser(prog="python -m dvla.runtimes.flower.keeper")
    p.add_argument("--state-dir", type=Path, required=True)
    p.add_argument("--site-id", required=True)
    p.add_argument("--run-id", type=int, required=True)
    p.add_argument("--node-id", type=int, required=True)
    p.add_argument("--watch", type=int, required=True, help="exit with this process (SuperNode)")
    p.add_argument("--idle-s", type=float, default=IDLE_S)
    p.add_argument("--data", default=None)
    a = p.parse_args(argv)
    configure_logging("info", json_logs=True)
    _watch(a.watch)
    keeper = Keeper(a.state_dir, a.site_id, a.run_id, a.node_id, a.data)

    def ready() -> None:
        sys.stdout.buffer.write(b"ready\n")
        sys.stdout.flush()
        os.dup2(2, 1)  # nothing more on the ready pipe: the SuperNode's log has the rest

    with structlog.contextvars.bound_contextvars(site=a.site_id):
        log.info("site.keeper_listening", run=a.run_id, node=a.node_id, pid=os.getpid())
        why = keeper.serve(a.idle_s, ready)
        log.info("site.keeper_exited", reason=why, tasks=keeper.served)
    return 0


if __name__ == "__main__":
    sys.exit(main())
