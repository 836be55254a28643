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

import os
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
        for data in messages:
            msg = decode_download_response(data)
            if msg.WhichOneof("item") == "chunk" and msg.chunk.seq < req.start_seq:
                continue  # the daemon resumed part of it from its download spool
            yield msg

    def upload(self, messages: Iterator[Any], timeout_s: float | None = None) -> Any:
        self.sent = [m.SerializeToString() for m in messages]
        # The server's verdict comes when the driver feeds these to its API; for the
        # daemon the stream is out, which is all a gRPC site knows before the answer too.
        return pb.UploadResponse(committed=True, committed_chunks=max(0, len(self.sent) - 2))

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
        return backend

    def _site_daemon(
        self, task: T.Task, kind: bytes, exp: Any, served: PartitionManifest | None
    ) -> tuple[SiteDaemon, TaskTransport]:
        """The site daemon for ``task`` over its own transport: the kept one where its
        digest still holds for what the task reads, else a new one (which takes it)."""
        from dvla.client.site import SiteDaemon

        backend = self._build(exp, served)
        transport = TaskTransport(task)
        # Only a join (the registration) and an initial upload send the digest; a round's
        # task registers too, but that registration stays on this side.
        reads_digest = kind == T.JOIN or _action(task) == pb.ROUND_ACTION_UPLOAD_INITIAL
        daemon = self._daemon
        if daemon is None or daemon.backend is not backend or (reads_digest and self._scope_moved):
            daemon = SiteDaemon(transport, exp, self.site_id, backend, self.state_dir, self.metrics)
            self._daemon, self._scope_moved = daemon, False
        else:
            daemon.rebind(transport, exp)  # each task brings its own session
        if kind == T.WORK and not reads_digest:
            self._scope_moved = True
        return daemon, transport

    def handle(self, task: T.Task) -> T.Task:
        """The reply to one task (see runtimes/push/tasks.py)."""
        from dvla.client.main import served_experiment

        kind = T.one(task, "kind")
        if kind not in (T.JOIN, T.WORK):
            raise ValueError(f"unknown task kind {kind[:16]!r}; valid: join, work")
        exp, served = served_experiment(
            pb.GetExperimentResponse.FromString(T.one(task, "experiment"))
        )
        with structlog.contextvars.bound_contextvars(site=self.site_id, experiment=exp.name):
            daemon, transport = self._site_daemon(task, kind, exp, served)
            if kind == T.JOIN:
                return {"register": daemon.register_request().SerializeToString()}
            try:
                daemon.run()
            finally:  # what this process's backend now holds, saved by its training
                self._personal_seen = self._personal_files()
            if transport.unmasked is not None:
                return {"unmask": transport.unmasked.SerializeToString()}
            return {"upload": transport.sent}


def _action(task: T.Task) -> int | None:
    """The round action a work task's plan gives (None: it carries none)."""
    if "wait" not in task:
        return None
    return int(pb.WaitRoundResponse.FromString(T.one(task, "wait")).action)
