"""``fl.execution: flower``: a Flower ServerApp that carries our federation's tasks.

Every decision stays ours: ``runtimes/push/server.py`` runs the federation (the fp32 master, the
strategy, sampling, the accept/refuse rules, checkpoints, rounds.jsonl) and hands this
adapter tasks to deliver; the ServerApp sends each as a Flower ``Message`` to the
SuperNode of its site and returns the reply. A task's entries ride in one
``ConfigRecord`` as bytes (the bf16 chunks as they are on our wire), so nothing is
converted to Flower's float arrays and back.

Sites are found by asking every node its site id (a ``query`` message); a SuperNode
names its site in ``--node-config 'site-id="site-0"'``, a simulated one by its partition.

Settings come from the run config (``flwr run --run-config``) or, for the simulation
engine started in process, from :func:`make_server_app`: ``experiment`` (the YAML),
``state-dir``, ``partition`` and ``bootstrap-site`` (optional), ``num-sites``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import structlog
from flwr.app import Context, Message, MessageType
from flwr.common.constant import ErrorCode
from flwr.serverapp import Grid, ServerApp

from dvla.common import exitcodes
from dvla.common.config import load_config
from dvla.common.diskfull import disk_full, disk_full_message
from dvla.runtimes import verdict
from dvla.runtimes.flower.records import RECORD, from_record, to_record
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import FederationFailed, SiteGone

log = structlog.get_logger("dvla.server")
HELLO = b"hello"
# In the state dir: how the federation ended, for the launch (the ServerApp runs in a
# process of Flower's, whose exit code the launch never sees).
OUTCOME_FILE = "flower_outcome.json"
# How often the ServerApp asks the SuperLink for the replies it waits on. Flower 1.42's
# Grid.send_and_receive asks every 3 s under a deployment (0.1 s in the simulation's
# in-memory grid), which a reply then waited up to on top of the site's work, in every
# exchange of a round; a pull of nothing is one small call to the SuperLink.
PULL_S = 0.05


def settings_of(context: Context, given: Mapping[str, Any] | None) -> dict[str, Any]:
    s: dict[str, Any] = dict(context.run_config)
    s.update(given or {})
    missing = [k for k in ("experiment", "state-dir") if not s.get(k)]
    if missing:
        raise ValueError(
            f"the decent-vla ServerApp needs run config {', '.join(missing)} "
            '(flwr run APP --run-config \'experiment="EXP.yaml" state-dir="DIR"\')'
        )
    return s


def _message(node: int, task: T.Task, kind: str) -> Message:
    return Message(to_record(task), dst_node_id=node, message_type=kind)


def _reply(msg: Message, site: str = "the site") -> T.Task | BaseException:
    if msg.has_error():
        if msg.error.code == ErrorCode.NODE_UNAVAILABLE:  # its SuperNode stopped heartbeating
            return SiteGone(f"the SuperNode of {site} is unavailable: {msg.error.reason}")
        return RuntimeError(f"the ClientApp of {site} failed: {msg.error.reason}")
    task = from_record(msg.content)
    if task is None:
        return ValueError(f"the reply carries no {RECORD!r} record")
    return task


def exchange(grid: Grid, messages: list[Message], timeout_s: float) -> list[Message]:
    """Send ``messages`` and return the replies that came within ``timeout_s``: what
    ``Grid.send_and_receive`` does, pulling every ``PULL_S`` instead of every 3 s. Sending
    gives each message its id (``metadata.message_id``)."""
    waiting = set(grid.push_messages(messages))
    deadline = time.monotonic() + timeout_s
    got: list[Message] = []
    while waiting:
        replies = list(grid.pull_messages(waiting))
        got += replies
        waiting -= {m.metadata.reply_to_message_id for m in replies}
        if not waiting or time.monotonic() >= deadline:
            break
        time.sleep(PULL_S)  # the Grid offers no wait for a reply: poll it
    return got


def _nodes(grid: Grid, want: int, timeout_s: float) -> list[int]:
    """The SuperNodes of this run, once ``want`` of them are connected."""
    deadline = time.monotonic() + timeout_s
    while True:
        nodes = sorted(grid.get_node_ids())
        if len(nodes) >= want:
            return nodes
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"{len(nodes)} of {want} SuperNodes connected within {timeout_s:.0f} s"
            )
        time.sleep(0.5)  # Flower's Grid offers no wait for nodes: poll it


def site_map(grid: Grid, nodes: list[int]) -> dict[str, int]:
    """Ask each node which site it is; one node per site."""
    hello = [_message(n, {"kind": HELLO}, MessageType.QUERY) for n in nodes]
    sites: dict[str, int] = {}
    for reply in exchange(grid, hello, 120):
        got = _reply(reply)
        if isinstance(got, BaseException):
            raise RuntimeError(f"node {reply.metadata.src_node_id}: {got}")
        sid = T.one(got, "site-id").decode()
        if sid in sites:
            raise RuntimeError(f"two SuperNodes say they are site {sid!r}: give each its own")
        sites[sid] = reply.metadata.src_node_id
    return sites


def serve(grid: Grid, context: Context, given: Mapping[str, Any] | None = None) -> int:
    from dvla.runtimes.push.server import run_federation

    s = settings_of(context, given)
    exp = load_config(s["experiment"])
    sites = site_map(grid, _nodes(grid, int(s.get("num-sites") or exp.num_clients), 300))
    log.info("flower.sites", sites=sorted(sites))
    # A site that answers nothing in a round's window has missed the round; without a
    # bound, a SuperNode that hangs (or dies while Flower still counts it online) would
    # hold the federation forever.
    timeout_s = math.ceil(exp.fl.round_timeout_s)

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        msgs = {sid: _message(sites[sid], t, MessageType.TRAIN) for sid, t in tasks.items()}
        by_node = {sites[sid]: sid for sid in tasks}
        out: dict[str, T.Task | BaseException] = {
            sid: SiteGone(
                f"no reply from the SuperNode of {sid} within fl.round_timeout_s = {timeout_s} s"
            )
            for sid in tasks
        }
        replies = exchange(grid, list(msgs.values()), timeout_s)
        # Sending gave each message its id. Flower's own error replies (a node gone) come
        # from the SuperLink, not the node: they are matched by the message they answer.
        by_id = {m.metadata.message_id: sid for sid, m in msgs.items()}
        for reply in replies:
            meta = reply.metadata
            sid = by_id.get(meta.reply_to_message_id) or by_node.get(meta.src_node_id)
            if sid is None:
                log.warning("flower.stray_reply", node=meta.src_node_id)
                continue
            out[sid] = _reply(reply, sid)
        return out

    state_dir = Path(s["state-dir"])
    path = state_dir / OUTCOME_FILE
    try:
        verdict.reserve(path)  # this run's verdict only, its space kept (runtimes/verdict.py)
        outcome = run_federation(
            exp,
            state_dir,
            sorted(sites),
            send,
            runtime="flower",
            partition=Path(s["partition"]) if s.get("partition") else None,
            bootstrap_site=s.get("bootstrap-site") or None,
        )
    except FederationFailed as err:
        verdict.record(path, {"done": False, "failed": str(err)})
        return exitcodes.UNREACHABLE
    except OSError as err:
        full = disk_full(err)  # a checkpoint, the round log, a spool, the metrics file
        if full is None:
            raise
        verdict.record(path, {"done": False, "disk_full": disk_full_message(full, state_dir)})
        return exitcodes.CHECKPOINT_FAILED
    verdict.record(path, {"done": outcome.done, "reason": outcome.reason})
    return exitcodes.OK if outcome.done else exitcodes.INTERRUPTED


def make_server_app(settings: Mapping[str, Any] | None = None) -> ServerApp:
    server_app = ServerApp()

    @server_app.main()
    def main(grid: Grid, context: Context) -> None:
        rc = serve(grid, context, settings)
        if rc != exitcodes.OK:
            raise RuntimeError("the federation stopped before its last round")

    return server_app


app = make_server_app()  # `flwr run`: [tool.flwr.app.components] serverapp
