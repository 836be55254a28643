"""The site's side under runtimes that push tasks (Flower, NVFlare): one task, one answer.

The site daemon (``client/site.py``) runs unchanged: its transport here is a
:class:`TaskTransport`, which answers the daemon's calls from what the task brought (the
experiment, the session, the round plan, the broadcast's chunks) and records what the
daemon sends (its registration, its upload stream) as the reply. The daemon's long poll
gets the task's plan once, then "done": one task is one round trip of the protocol.

A :class:`TaskSite` keeps the built policy backend between tasks when the runtime reuses
its process (Flower's simulation engine, NVFlare's client), and rebuilds it from the
site's state directory (personal parameters, spool) when the runtime starts a process per
task; either way the scope itself arrives with every round's broadcast. It keeps the site
daemon with the backend too: a daemon takes the scope's fp32 digest when it is built, a
full pass over the scope, which one per task made a pass per round at paper scale.

A runtime may also hand a site's tasks to whichever of its worker processes is free
(Flower's simulation engine does; each of its workers keeps one site): a kept backend is then
stale once another process of the same site has trained and saved its personal state
(optimizer moments, scheduler step, personal parameters). Before each task the site
compares the state directory's personal files with those it last loaded or wrote, and
reloads them when they moved.
"""

from __future__ import annotations

import itertools
import os
import secrets
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog
from prometheus_client import CollectorRegistry

from dvla.client.metrics import ClientMetrics
from dvla.client.transport import TransportError
from dvla.common.chunkwire import decode_download_response
from dvla.common.partition import PartitionManifest
from dvla.runtimes.push import parts
from dvla.runtimes.push import tasks as T
from dvla.v1 import federation_pb2 as pb

if TYPE_CHECKING:
    from dvla.client.site import SiteDaemon

log = structlog.get_logger("dvla.client")


class TaskTransport:
    """A site transport that replays one task and records the site's answer."""

    def __init__(self, task: T.Task) -> None:
        self.task = task
        self.waits = 0
        self.sent: list[bytes] = []
        # A split scope (runtimes/push/parts.py): the broadcast's earlier windows, spooled
        # by PART tasks, come before the task's own; an upload past the reply's budget is
        # spooled to ``upload_spool`` (both set by TaskSite.handle).
        self.earlier: list[Path] = []
        self.upload_spool: Path | None = None
        self.spooled = False
        self.registration: pb.RegisterRequest | None = None
        self.unmasked: pb.UnmaskReply | None = None  # a secure-aggregation reveal

    def get_experiment(self, req: pb.GetExperimentRequest, wait_s: float) -> Any:
        return pb.GetExperimentResponse.FromString(T.one(self.task, "experiment"))

    def register(self, req: pb.RegisterRequest) -> pb.RegisterResponse:
        self.registration = req
        if "session" not in self.task:
            raise TransportError("UNAVAILABLE", "no session yet: this task only joins")
        return pb.RegisterResponse.FromString(T.one(self.task, "session"))

    def wait_round(
        self, req: pb.WaitRoundRequest, waker: threading.Event
    ) -> pb.WaitRoundResponse | None:
        self.waits += 1
        if self.waits == 1 and "wait" in self.task:
            return pb.WaitRoundResponse.FromString(T.one(self.task, "wait"))
        # The task's work is done; the next one comes with the runtime's next message.
        return pb.WaitRoundResponse(action=pb.ROUND_ACTION_DONE)

    def heartbeat(self, req: pb.HeartbeatRequest) -> pb.HeartbeatResponse:
        return pb.HeartbeatResponse(round_open=True)  # the server's driver keeps the lease

    def unmask(self, req: pb.UnmaskReply) -> pb.UnmaskAck:
        # Checked when the driver hands it to the API, as an upload is.
        self.unmasked = req
        return pb.UnmaskAck(accepted=True)

    def download(self, req: pb.DownloadRequest) -> Iterator[Any]:
        messages = T.many(self.task, "download")
        if not messages:
            raise TransportError("FAILED_PRECONDITION", "this task carries no broadcast")
        for data in itertools.chain(parts.iterate(self.earlier), messages):
            msg = decode_download_response(data)
            if msg.WhichOneof("item") == "chunk" and msg.chunk.seq < req.start_seq:
                continue  # the daemon resumed part of it from its download spool
            yield msg

    def upload(self, messages: Iterator[Any], timeout_s: float | None = None) -> Any:
        budget = T.number(self.task, "budget") if "budget" in self.task else None
        self.sent, size, self.spooled = [], 0, False
        count = 0

        def stream() -> Iterator[bytes]:
            nonlocal count
            for m in messages:
                count += 1
                yield m.SerializeToString()

        rest = stream()
        for data in rest:
            self.sent.append(data)
            size += len(data)
            if budget is not None and size > budget and self.upload_spool is not None:
                # Past one reply: the whole stream goes to disk, the reply carries windows.
                parts.write(self.upload_spool, itertools.chain(self.sent, rest))
                self.sent, self.spooled = [], True
                break
        # The server's verdict comes when the driver feeds these to its API; for the
        # daemon the stream is out, which is all a gRPC site knows before the answer too.
        return pb.UploadResponse(committed=True, committed_chunks=max(0, count - 2))

    def reply(self) -> T.Task:
        """The reply to a work task: the upload stream, or its first window and where the
        next starts (the driver pulls the rest)."""
        if not self.spooled:
            return {"upload": self.sent}
        assert self.upload_spool is not None
        reply = _window(self.upload_spool, 0, T.number(self.task, "budget"))
        reply["upload-id"] = self.upload_spool.name[3:].encode()
        return reply

    def close(self) -> None:
        return None


class TaskSite:
    """One site of a push runtime: builds its backend once, answers tasks."""

    def __init__(self, site_id: str, state_dir: Path, data: str | None = None) -> None:
        self.site_id = site_id
        self.state_dir = Path(state_dir)
        self.data = data
        self.metrics = ClientMetrics(CollectorRegistry())
        self._backend: Any = None
        self._built_for: str | None = None  # the experiment hash the backend was built for
        self._daemon: SiteDaemon | None = None  # over self._backend, reused by later tasks
        # A task has run that may have written the scope (a round's global, its training)
        # since the kept daemon took its digest.
        self._scope_moved = False
        # The kept backend's scope is as it was built (no round has written it): its
        # digest is the one kept in the state directory (runtimes/push/initial_digest.py).
        self._as_built = False
        # The personal files as the kept backend last loaded or wrote them.
        self._personal_seen: tuple[tuple[str, int, int, int], ...] = ()

    @property
    def personal_dir(self) -> Path:
        return self.state_dir / "personal"

    def _personal_files(self) -> tuple[tuple[str, int, int, int], ...]:
        """Name, inode, mtime and size of each personal file: a file saved again (written
        aside and renamed into place) changes its inode."""
        try:
            entries = list(os.scandir(self.personal_dir))
        except FileNotFoundError:
            return ()
        out = []
        for e in entries:
            st = e.stat()
            out.append((e.name, st.st_ino, st.st_mtime_ns, st.st_size))
        return tuple(sorted(out))

    def _build(self, exp: Any, served: PartitionManifest | None) -> Any:
        from argparse import Namespace

        from dvla.client.backends import build_backend
        from dvla.client.main import site_data

        if self._backend is not None and self._built_for == exp.config_hash():
            on_disk = self._personal_files()
            if on_disk == self._personal_seen:
                return self._backend
            # Another process of this site trained since this one last did: carry on from
            # its personal state, as a process started now would.
            log.info("site.state_reloaded", reason="personal state saved by another process")
            self._daemon = None  # the personal part of the scope moved: a new digest
            if self._backend.load_personal(self.personal_dir):
                self._personal_seen = on_disk
                return self._backend
        self.state_dir.mkdir(parents=True, exist_ok=True)
        args = Namespace(site_id=self.site_id, data=self.data, partition=None)
        backend = build_backend(
            exp, site_id=self.site_id, data=site_data(args, served), state_dir=self.state_dir
        )
        self._personal_seen = self._personal_files()
        backend.load_personal(self.personal_dir)
        self._backend, self._built_for = backend, exp.config_hash()
        self._as_built = True
        log.info("site.backend_built", backend=backend.name, pid=os.getpid())
        return backend

    def _site_daemon(
        self, task: T.Task, kind: bytes, exp: Any, served: PartitionManifest | None
    ) -> tuple[SiteDaemon, TaskTransport]:
        """The site daemon for ``task`` over its own transport: the kept one where its
        digest still holds for what the task reads, else a new one (which takes it)."""
        backend = self._build(exp, served)
        transport = TaskTransport(task)
        # Only a join (the registration) and an initial upload send the digest; a round's
        # task registers too, but that registration stays on this side.
        reads_digest = kind == T.JOIN or _action(task) == pb.ROUND_ACTION_UPLOAD_INITIAL
        daemon = self._daemon
        if daemon is None or daemon.backend is not backend or (reads_digest and self._scope_moved):
            daemon = self._new_daemon(transport, exp, backend)
            self._daemon, self._scope_moved = daemon, False
        else:
            daemon.rebind(transport, exp)  # each task brings its own session
        if kind == T.WORK and not reads_digest:
            self._scope_moved, self._as_built = True, False
        return daemon, transport

    def _new_daemon(self, transport: TaskTransport, exp: Any, backend: Any) -> SiteDaemon:
        """A daemon over ``backend``; its initial digest the one kept for this backend as
        built where that holds, so a daemon built again over an unchanged scope takes no
        full pass (one per task where a process lives for one message)."""
        from dvla.client.site import SiteDaemon
        from dvla.runtimes.push import initial_digest

        key = None
        if self._as_built:
            personal = self._personal_seen
            key = initial_digest.cache_key(exp, self.site_id, self.data, backend, personal)
        kept = initial_digest.load(self.state_dir, key) if key else None
        site, state, metrics = self.site_id, self.state_dir, self.metrics
        daemon = SiteDaemon(transport, exp, site, backend, state, metrics, initial_sha256=kept)
        log.info("site.initial_digest", kept=kept is not None, as_built=key is not None)
        if key and kept is None:
            initial_digest.store(self.state_dir, key, daemon.initial_sha256)
        return daemon

    def handle(self, task: T.Task) -> T.Task:
        """The reply to one task (see runtimes/push/tasks.py)."""
        from dvla.client.main import served_experiment

        kind = T.one(task, "kind")
        if kind == T.PART:
            return self._part(task)
        if kind == T.PULL:
            return self._pull(task)
        if kind not in (T.JOIN, T.WORK):
            raise ValueError(f"unknown task kind {kind[:16]!r}; valid: join, work, part, pull")
        exp, served = served_experiment(
            pb.GetExperimentResponse.FromString(T.one(task, "experiment"))
        )
        with structlog.contextvars.bound_contextvars(site=self.site_id, experiment=exp.name):
            daemon, transport = self._site_daemon(task, kind, exp, served)
            if kind == T.JOIN:
                return {"register": daemon.register_request().SerializeToString()}
            transport.earlier = self._earlier(task)
            parts.clear(self.state_dir, "up-")  # an upload the driver stopped pulling
            transport.upload_spool = parts.upload_spool(self.state_dir, secrets.token_hex(8))
            try:
                daemon.run()
            finally:  # what this process's backend now holds, saved by its training
                self._personal_seen = self._personal_files()
                if transport.earlier:
                    parts.clear(self.state_dir, "down-")
            if transport.unmasked is not None:
                return {"unmask": transport.unmasked.SerializeToString()}
            return transport.reply()

    # ------------------------------------------------ a scope in parts (parts.py)
    def _part(self, task: T.Task) -> T.Task:
        """Spool one window of the broadcast; its round's work task comes after the last."""
        ident = parts.check_id(T.one(task, "download-id"), "download-id")
        part = T.number(task, "part")
        if part == 0:  # a new broadcast: the windows of an earlier one are stale
            parts.clear(self.state_dir, "down-")
        elif not parts.download_part(self.state_dir, ident, part - 1).exists():
            raise ValueError(f"download part {part} of {ident!r} came before part {part - 1}")
        parts.write(parts.download_part(self.state_dir, ident, part), T.many(task, "download"))
        return {"part": T.num(part)}

    def _earlier(self, task: T.Task) -> list[Path]:
        """The spooled windows a work task's broadcast continues; ValueError if one is
        missing (this state directory did not get them all)."""
        if "parts" not in task:
            return []
        ident = parts.check_id(T.one(task, "download-id"), "download-id")
        paths = [
            parts.download_part(self.state_dir, ident, i) for i in range(T.number(task, "parts"))
        ]
        missing = [p.name for p in paths if not p.exists()]
        if missing:
            raise ValueError(f"the broadcast's spooled parts {missing} are missing")
        return paths

    def _pull(self, task: T.Task) -> T.Task:
        """The next window of an upload spooled by the last work task."""
        ident = parts.check_id(T.one(task, "upload-id"), "upload-id")
        path = parts.upload_spool(self.state_dir, ident)
        if not path.exists():
            raise ValueError(f"no spooled upload {ident!r}: its work task ran elsewhere or ended")
        return _window(path, T.number(task, "offset"), T.number(task, "budget"))


def _window(path: Path, offset: int, budget: int) -> T.Task:
    """A window of the upload spooled at ``path`` from byte ``offset``, with the offset
    of the next; the spool is removed once its last window is out."""
    window, nxt = parts.read(path, offset, budget)
    if nxt is None:
        path.unlink(missing_ok=True)
        return {"upload": window}
    return {"upload": window, "offset": T.num(nxt)}


def _action(task: T.Task) -> int | None:
    """The round action a work task's plan gives (None: it carries none)."""
    if "wait" not in task:
        return None
    return int(pb.WaitRoundResponse.FromString(T.one(task, "wait")).action)
