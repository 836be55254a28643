"""``fl.execution: flower``: a Flower ClientApp around our site (``runtimes/push/site.py``).

A ``query`` message asks which site this node is; a ``train`` message is one task of the
federation protocol (``runtimes/push/tasks.py``) and its reply is the site's answer, both as
bytes in one ``ConfigRecord``. The site is the unchanged site daemon over a task
transport: same backend, same scope, same bf16 delta bytes as over gRPC.

Under the deployment runtime every message gets a ``flwr-clientapp`` process of its own,
which exits after its reply: there a train task goes to the site's keeper
(``runtimes/flower/keeper.py``), one process per run and node that keeps the built
backend across rounds. ``site-keeper="off"`` in the node config (or ``DVLA_SITE_KEEPER=off``
in the SuperNode's environment) answers in the ClientApp itself, the backend rebuilt per
message; ``keeper-idle-s`` bounds an idle keeper's life.

The node's settings: ``--node-config 'site-id="site-0" state-dir="DIR" data="REPO"'`` on
a SuperNode; under the simulation engine the site is ``site-<partition-id>`` and its state
directory ``<sites-dir>/site-<partition-id>`` (``sites-dir`` from
:func:`make_client_app` or the run config).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from flwr.app import Context, Message
from flwr.clientapp import ClientApp

from dvla.runtimes.flower.records import RECORD, from_record, to_record
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.site import TaskSite

# The site this process last served, kept while the runtime reuses the process. One at
# most: the simulation engine may hand another site's task to this worker, and each site
# holds a built policy backend (host and device memory); the site it replaces is dropped
# and, served here again later, rebuilt from its state directory.
_SITES: dict[tuple[str, str], TaskSite] = {}


def node_settings(context: Context, given: Mapping[str, Any] | None) -> dict[str, Any]:
    s: dict[str, Any] = {**dict(context.run_config), **(given or {}), **dict(context.node_config)}
    if not s.get("site-id") and "partition-id" in s:  # the simulation engine's nodes
        s["site-id"] = f"site-{int(s['partition-id'])}"
    if not s.get("state-dir") and s.get("sites-dir") and s.get("site-id"):
        s["state-dir"] = str(Path(s["sites-dir"]) / s["site-id"])
    missing = [k for k in ("site-id", "state-dir") if not s.get(k)]
    if missing:
        raise ValueError(
            f"this SuperNode needs node config {', '.join(missing)} "
            '(flower-supernode --node-config \'site-id="site-0" state-dir="DIR"\')'
        )
    return s


def _site(s: Mapping[str, Any]) -> TaskSite:
    key = (str(s["site-id"]), str(s["state-dir"]))
    if key not in _SITES:
        _SITES.clear()
        _SITES[key] = TaskSite(key[0], Path(key[1]), data=s.get("data") or None)
    return _SITES[key]


def _keeps_nothing(s: Mapping[str, Any]) -> bool:
    """This process answers one message and exits (Flower's ``flwr-clientapp``): what it
    built would go with it, so a keeper holds the site instead."""
    off = ("off", "false", "0")
    if str(s.get("site-keeper", os.environ.get("DVLA_SITE_KEEPER", ""))).lower() in off:
        return False
    return Path(sys.argv[0]).name == "flwr-clientapp"


def _task(msg: Message) -> T.Task:
    task = from_record(msg.content)
    if task is None:
        raise ValueError(f"the message carries no {RECORD!r} record: not a decent-vla task")
    return task


def _answer(msg: Message, reply: T.Task) -> Message:
    return Message(to_record(reply), reply_to=msg)


def make_client_app(settings: Mapping[str, Any] | None = None) -> ClientApp:
    client_app = ClientApp()

    @client_app.query()
    def query(msg: Message, context: Context) -> Message:
        s = node_settings(context, settings)
        return _answer(msg, {"site-id": str(s["site-id"]).encode()})

    @client_app.train()
    def train(msg: Message, context: Context) -> Message:
        s = node_settings(context, settings)
        if _keeps_nothing(s):
            from dvla.runtimes.flower.keeper import forward

            return _answer(msg, forward(_task(msg), s, context.run_id, context.node_id))
        return _answer(msg, _site(s).handle(_task(msg)))

    return client_app


app = make_client_app()  # `flwr run`: [tool.flwr.app.components] clientapp
