"""The server's side under runtimes that push tasks to sites (Flower, NVFlare).

The federation is the same one ``dvla-server`` runs: ``Federation`` holds the round state,
the ``Coordinator`` opens, closes, folds and checkpoints rounds, and the ``FederationAPI``
(``server/api.py``) accepts or refuses every request with its stable reasons. Only the
carrier differs. Over gRPC each site calls the API through the servicer; here the runtime
cannot let a site call, so this driver makes a site's calls on its behalf, in process,
with a ``Caller`` of its own, and ships what the site needs in a task
(``runtimes/push/tasks.py``): its session, the round plan, the broadcast's chunks. The
site's reply, its upload stream, goes into the API's upload as a gRPC stream's would. A
refusal comes back as the ``FederationError`` the servicer would have answered with. A
runtime adapter gives the driver one function: send these tasks to these sites and return
their replies.
"""

from __future__ import annotations

import contextlib
import secrets
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import structlog

from dvla.common import __version__
from dvla.common.chunkwire import decode_upload_request
from dvla.runtimes.push import parts
from dvla.runtimes.push import tasks as T
from dvla.server.api import FederationAPI
from dvla.server.caller import Caller, LocalCall
from dvla.server.coordinator import Coordinator, Outcome
from dvla.server.federation import Federation
from dvla.server.refusals import status_message
from dvla.server.sites import FederationError
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.server")

# site id -> task in; site id -> reply (or the exception that stood for it) out.
Send = Callable[[dict[str, T.Task]], dict[str, "T.Task | BaseException"]]


class SiteGone(RuntimeError):
    """What a runtime's ``send`` returns for a site it cannot reach any more: its node
    stopped (Flower's SuperNode missed its heartbeats, NVFlare's client is dead) or it
    gave no reply within ``fl.round_timeout_s``. The driver stops sending it tasks, so
    its lease lapses and open rounds close by quorum without it."""


class UploadCut(RuntimeError):
    """A split upload's next window did not come (the site failed or left mid-stream):
    the API keeps what it committed, as for a gRPC stream cut short."""


class FederationFailed(RuntimeError):
    """The federation cannot go on: too few sites are left for its quorum. The message
    names the sites that left and why."""


def _why(err: FederationError) -> str:
    """A refusal as a site is counted out with: its code, reason and message."""
    return f"{err.code} {err.reason}: {status_message(err)}"


class PushDriver:
    """Runs one federation to its end over a push runtime's ``send``."""

    def __init__(
        self,
        fed: Federation,
        sites: list[str],
        send: Send,
        *,
        runtime: str,
        poll_s: float = 2.0,
        message_bytes: int | None = None,
    ) -> None:
        if not sites:
            raise ValueError("a federation needs at least one site")
        self.fed = fed
        self.sites = list(sites)
        self.send = send
        self.runtime = runtime
        self.poll_s = poll_s
        self.api = FederationAPI(fed, __version__)
        self.sessions: dict[str, pb.RegisterResponse] = {}
        self.registrations: dict[str, pb.RegisterRequest] = {}
        self.after: dict[str, int] = {}  # the round each site last answered
        self.refused: dict[str, str] = {}  # sites out of the federation, and why
        self.failure: str | None = None  # why the federation cannot go on, once it cannot
        self._idle = threading.Event()  # never set: the pause between retries
        # The bytes a task or a reply may carry (runtimes/push/parts.py): a bigger scope
        # goes in parts each way, in smaller windows under a simulation (the framework's
        # engine holds its copies in this process).
        self.budget = parts.message_budget(
            message_bytes,
            sites=len(self.sites),
            simulation=fed.exp.fl.runtime_mode == "simulation",
        )
        # Tasks sent, by kind: what a split scope costs in round trips (push.messages).
        self.messages: Counter[str] = Counter()
        # Sites whose broadcast is out in parts: (download id, parts sent, next seq).
        self._parts: dict[str, tuple[str, int, int]] = {}

    # --------------------------------------------------------------------- API calls
    @contextlib.contextmanager
    def _caller(self, site: str) -> Iterator[Caller]:
        """One call made for ``site``, ended (its stream's place given back) on exit. The
        runtime authenticated the site: its id is the one it was given."""
        call = LocalCall()
        try:
            yield Caller(f"{self.runtime}:{site}", identity=site, call=call, gone=(UploadCut,))
        finally:
            call.end()

    def _call(self, site: str, method: Callable[[Any, Caller], Any], request: Any) -> Any:
        with self._caller(site) as caller:
            return method(request, caller)

    def _experiment(self, site: str) -> bytes:
        resp = self._call(
            site,
            self.api.get_experiment,
            pb.GetExperimentRequest(site_id=site, software_version=__version__),
        )
        out: bytes = resp.SerializeToString()
        return out

    def _send(self, tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        self.messages.update(T.one(t, "kind").decode() for t in tasks.values())
        return self.send(tasks)

    def _download(self, site: str, plan: pb.RoundPlan, start_seq: int) -> tuple[list[bytes], int]:
        """One window of the broadcast from chunk ``start_seq`` (the header only with the
        first): a fresh read of the broadcast file the server keeps, so the driver holds
        one window of a site at a time. The seq the next window starts at, -1 at the end."""
        req = pb.DownloadRequest(
            site_id=site,
            session_token=self.sessions[site].session_token,
            round=plan.round,
            start_seq=start_seq,
        )
        out: list[bytes] = []
        size, chunks = 0, 0
        with self._caller(site) as caller:
            stream = self.api.download(req, caller)
            try:
                for m in stream:
                    if isinstance(m, pb.DownloadResponse):
                        item = m.WhichOneof("item")
                        if item == "header" and start_seq:
                            continue  # the site has it from the first window
                        out.append(m.SerializeToString())
                        if item == "trailer":
                            return out, -1
                        continue
                    data = m.SerializeToString()
                    if chunks and size + len(data) > self.budget:
                        return out, m.seq  # not counted: the generator stops at its yield
                    out.append(data)
                    size, chunks = size + len(data), chunks + 1
            finally:
                stream.close()  # type: ignore[attr-defined]
        raise RuntimeError(f"the broadcast for {site} ended without a trailer")

    def _upload(self, site: str, reply: T.Task) -> pb.UploadResponse:
        """A site's upload stream into the API, its windows pulled one at a time."""

        def stream() -> Iterator[Any]:
            part = reply
            while True:
                # Taken out of the task as it is fed: the reply (still referenced by the
                # step's replies) must not keep its first window while the rest is pulled.
                window = T.many(part, "upload")[::-1]
                part.pop("upload", None)
                while window:  # each message dropped once fed
                    yield decode_upload_request(window.pop())
                if "offset" not in part:
                    return
                part = self._pull(site, T.one(reply, "upload-id"), T.one(part, "offset"))

        resp: pb.UploadResponse = self._call(site, self.api.upload, stream())
        return resp

    def _pull(self, site: str, ident: bytes, offset: bytes) -> T.Task:
        task: T.Task = {
            "kind": T.PULL,
            "upload-id": ident,
            "offset": offset,
            "budget": T.num(self.budget),
        }
        got = self._send({site: task}).get(site, TimeoutError("no reply"))
        if isinstance(got, BaseException):
            raise UploadCut(f"the next window of {site}'s upload did not come: {got}")
        return got

    def _unmask(self, site: str, reply: T.Task) -> None:
        """A site's secure-aggregation reveals, into the API as a gRPC Unmask would."""
        try:
            req = pb.UnmaskReply.FromString(T.one(reply, "unmask"))
            req.session_token = self.sessions[site].session_token
            self._call(site, self.api.unmask, req)
        except FederationError as err:
            log.warning("push.unmask_refused", site=site, reason=err.reason)
            if err.reason == "secagg_lie":
                self._drop(site, _why(err))
        except ValueError as err:
            self._drop(site, f"malformed unmask reply: {err}")

    # --------------------------------------------------------------------- phases
    def _join(self) -> None:
        tasks = {s: {"kind": T.JOIN, "experiment": self._experiment(s)} for s in self.sites}
        replies = self._send(tasks)
        for site in self.sites:  # in the federation's order: a bootstrap site goes first
            reply = replies.get(site, TimeoutError("no reply"))
            if isinstance(reply, BaseException):
                self._drop(site, f"join failed: {reply}")
                continue
            try:
                req = pb.RegisterRequest.FromString(T.one(reply, "register"))
            except ValueError as err:
                self._drop(site, f"malformed join reply: {err}")
                continue
            if req.site_id != site:
                self._drop(site, f"site {site!r} registered as {req.site_id[:64]!r}")
                continue
            self.registrations[site] = req
        self._register_pending()

    def _register_pending(self) -> None:
        """Register the sites not registered yet; a site the server asks to retry (the
        scope's bootstrap site has not uploaded yet) stays pending for the next step."""
        for site, req in self.registrations.items():
            if site in self.sessions or site in self.refused:
                continue
            try:
                self.sessions[site] = self._call(site, self.api.register, req)
            except FederationError as err:
                if err.code in ("UNAVAILABLE", "RESOURCE_EXHAUSTED", "ABORTED"):
                    log.info("push.register_retry", site=site, reason=err.reason)
                    continue
                self._drop(site, _why(err))
                continue
            self.after[site] = self.sessions[site].completed_rounds
            log.info("push.joined", site=site, runtime=self.runtime)

    def _drop(self, site: str, why: str) -> None:
        self.refused[site] = why
        log.warning("push.site_refused", site=site, runtime=self.runtime, error=why)

    def _wait(self, site: str) -> pb.WaitRoundResponse | None:
        req = pb.WaitRoundRequest(
            site_id=site,
            session_token=self.sessions[site].session_token,
            after_round=self.after[site],
            max_wait_s=self.poll_s,
        )
        try:
            resp: pb.WaitRoundResponse = self._call(site, self.api.wait_round, req)
        except FederationError as err:
            if err.code != "UNAUTHENTICATED":
                self._drop(site, _why(err))
                return None
            # The session lapsed (the site was out of contact past its lease): register
            # it again as it registered first; its next task carries the new session.
            log.info("push.reregister", site=site)
            try:
                self.sessions[site] = self._call(site, self.api.register, self.registrations[site])
            except FederationError as again:
                self._drop(site, _why(again))
            return None
        return resp

    def _task(self, site: str, resp: pb.WaitRoundResponse, experiment: bytes) -> T.Task:
        """The site's next task of this step: a PART of a broadcast bigger than the
        budget, or the WORK task (with the broadcast's last, or only, window)."""
        task: T.Task = {
            "kind": T.WORK,
            "experiment": experiment,
            "session": self.sessions[site].SerializeToString(),
            "wait": resp.SerializeToString(),
            "budget": T.num(self.budget),
        }
        if resp.action != pb.ROUND_ACTION_TRAIN:
            return task
        ident, sent, seq = self._parts.pop(
            site, (f"r{resp.plan.round}-{secrets.token_hex(4)}", 0, 0)
        )
        window, nxt = self._download(site, resp.plan, seq)
        if nxt >= 0:
            self._parts[site] = (ident, sent + 1, nxt)
            return {
                "kind": T.PART,
                "download-id": ident.encode(),
                "part": T.num(sent),
                "download": window,
            }
        task["download"] = window
        if sent:
            task.update({"download-id": ident.encode(), "parts": T.num(sent)})
        return task

    def _deliver(
        self, work: dict[str, pb.WaitRoundResponse], experiment: bytes
    ) -> dict[str, T.Task | BaseException]:
        """Each site's work task, after the PART tasks of a broadcast too big for one;
        every site's next part goes out in one send, so sites receive at once."""
        out: dict[str, T.Task | BaseException] = {}
        tasks = {s: self._task(s, a, experiment) for s, a in work.items()}
        while tasks:
            replies = self._send(tasks)
            nxt: dict[str, T.Task] = {}
            for site, reply in replies.items():
                if tasks[site]["kind"] != T.PART:
                    out[site] = reply
                elif isinstance(reply, BaseException):
                    self._parts.pop(site, None)
                    out[site] = reply
                elif reply.get("part") != tasks[site]["part"]:
                    self._parts.pop(site, None)
                    want = T.number(tasks[site], "part")
                    out[site] = ValueError(f"{site} acked {reply.get('part')!r}, not part {want}")
                else:
                    nxt[site] = self._task(site, work[site], experiment)
            tasks = nxt
        return out

    def _heartbeats(self, rounds: dict[str, int], stop: threading.Event) -> None:
        """Keep the leases of sites whose tasks are out: the runtime says they work."""
        interval = max(0.5, self.fed.exp.server.lease_s / 4)
        while not stop.wait(interval):
            for site, rnd in rounds.items():
                req = pb.HeartbeatRequest(
                    site_id=site,
                    session_token=self.sessions[site].session_token,
                    round=rnd,
                    state="training",
                )
                try:
                    self._call(site, self.api.heartbeat, req)
                except FederationError as err:
                    log.debug("push.heartbeat_refused", site=site, error=_why(err))

    def _step(self, pool: ThreadPoolExecutor, experiment: bytes) -> bool:
        """One exchange: ask every site's next action, send the work; False when done."""
        self._register_pending()
        live = [s for s in self.sites if s in self.sessions and s not in self.refused]
        pending = [s for s in self.registrations if s not in self.sessions | self.refused.keys()]
        need = self.fed.exp.min_sites  # live sites a round needs to open, and its quorum
        if self.refused and len(live) + len(pending) < need:
            # Without this a round short of its quorum waits for the dropped sites forever.
            left = "; ".join(f"{s}: {why}" for s, why in sorted(self.refused.items()))
            self.failure = (
                f"{len(live) + len(pending)} of {len(self.sites)} sites left, quorum "
                f"{need} (fl.min_sites); gone: {left}"
            )
            return False
        if not live:  # only sites waiting for the bootstrap site's scope: wait a little
            self._idle.wait(self.poll_s / 4)
            return bool(pending)
        answers = dict(zip(live, pool.map(self._wait, live), strict=True))
        if not pending and all(
            a is not None and a.action == pb.ROUND_ACTION_DONE for a in answers.values()
        ):
            return False
        work = {
            s: a
            for s, a in answers.items()
            if a is not None
            and a.action
            in (pb.ROUND_ACTION_TRAIN, pb.ROUND_ACTION_UPLOAD_INITIAL, pb.ROUND_ACTION_UNMASK)
        }
        if not work:
            return True
        rounds = {s: a.plan.round for s, a in work.items()}
        stop = threading.Event()
        hb = threading.Thread(target=self._heartbeats, args=(rounds, stop), daemon=True)
        hb.start()
        try:  # the leases are kept while a split upload's windows are pulled too
            self._replies(self._deliver(work, experiment), work)
        finally:
            stop.set()
            hb.join()
        return True

    def _replies(
        self, replies: dict[str, T.Task | BaseException], work: dict[str, pb.WaitRoundResponse]
    ) -> None:
        for site, reply in replies.items():
            a = work[site]
            rnd = a.plan.round if a.action == pb.ROUND_ACTION_TRAIN else 0
            if isinstance(reply, SiteGone):
                self._drop(site, f"gone in round {rnd}: {reply}")
                continue
            if isinstance(reply, BaseException):
                log.warning("push.task_failed", site=site, round=rnd, error=str(reply))
                continue
            if a.action == pb.ROUND_ACTION_UNMASK:
                self._unmask(site, reply)
                continue
            try:
                resp = self._upload(site, reply)
            except UploadCut as err:
                log.warning("push.upload_cut", site=site, round=rnd, error=str(err))
                continue
            except FederationError as err:
                log.warning("push.upload_refused", site=site, round=rnd, reason=err.reason)
                if err.reason != "round_closed":
                    self._drop(site, _why(err))
                continue
            except ValueError as err:
                self._drop(site, f"malformed reply: {err}")
                continue
            if resp.committed:
                self.after[site] = rnd

    def run(self) -> Outcome:
        outcome: dict[str, Outcome] = {}

        def coordinate() -> None:
            outcome["o"] = Coordinator(self.fed).run()

        coord = threading.Thread(target=coordinate, name="dvla-coordinator", daemon=True)
        coord.start()
        try:
            self._join()
            experiment = self._experiment(self.sites[0])
            with ThreadPoolExecutor(len(self.sites), thread_name_prefix="dvla-push") as pool:
                while coord.is_alive() and self._step(pool, experiment):
                    pass
        finally:
            if not self.fed.done:
                self.fed.stop()
            coord.join()
            log.info(
                "push.messages", runtime=self.runtime, budget_bytes=self.budget, **self.messages
            )
        # A full disk (fed.halted, raised by run_federation) is why sites were refused.
        if self.failure is not None and not self.fed.done and self.fed.halted is None:
            log.error("push.failed", runtime=self.runtime, reason=self.failure)
            raise FederationFailed(self.failure)
        return outcome.get("o", Outcome(False, "coordinator ended without an outcome"))


def run_federation(
    exp: Any,
    state_dir: Path,
    sites: list[str],
    send: Send,
    *,
    runtime: str,
    partition: Path | None = None,
    bootstrap_site: str | None = None,
) -> Outcome:
    """The server of one experiment under a push runtime: what ``dvla-server`` does,
    minus gRPC (same state directory, checkpoints, rounds.jsonl and metrics file)."""
    from argparse import Namespace

    from prometheus_client import CollectorRegistry

    from dvla.common.diskfull import disk_full
    from dvla.common.httpd import write_final_metrics
    from dvla.server.main import _partition, _StateLock
    from dvla.server.metrics import ServerMetrics
    from dvla.server.scope import expected_scope

    state_dir.mkdir(parents=True, exist_ok=True)
    _lock = _StateLock(state_dir)
    structlog.contextvars.bind_contextvars(experiment=exp.name)
    registry = CollectorRegistry()
    metrics = ServerMetrics(registry)
    scope = expected_scope(exp, bootstrap_site)
    manifest = _partition(exp, Namespace(partition=str(partition) if partition else None))
    fed = Federation(exp, state_dir, metrics, scope=scope, partition=manifest)
    try:
        driver = PushDriver(fed, sites, send, runtime=runtime)
        log.info(
            "push.started",
            runtime=runtime,
            sites=len(sites),
            total_rounds=fed.total_rounds,
            message_bytes=driver.budget,  # the windows a bigger scope travels in
        )
        outcome = driver.run()
    finally:
        # Its failure never replaces the error the federation stops on (common/diskfull.py).
        failed = write_final_metrics(str(state_dir / "metrics.prom"), registry)
    full = fed.halted or disk_full(failed)
    if full is not None:
        # A request met a full disk (server/transfers.py halted the federation), or only
        # the metrics file did: raised as dvla-server's _run raises it, for the runtime
        # to exit 6 (exitcodes.CHECKPOINT_FAILED: not restarted, what is on disk intact).
        log.error("push.stopped", runtime=runtime, reason="disk_full", completed=fed.completed)
        raise full
    log.info("push.stopped", runtime=runtime, reason=outcome.reason, completed=fed.completed)
    return outcome
