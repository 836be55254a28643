"""The site's side under NVIDIA FLARE (``fl.execution: nvflare``): a Client API script.

NVFlare's client for a site runs this loop (``flare.init()``, then receive, answer, send
until the job ends) on a thread of its job process; each message is one task of the
federation protocol (``runtimes/push/tasks.py``) and its answer is the site's reply, both as one
``tasks.pack`` blob in a uint8 array (``runtimes/nvflare/controller.py`` holds the other end
and the reason for the format). The site is the unchanged site daemon over a task
transport (``runtimes/push/site.py``): same backend, same scope, same bf16 delta bytes as over
gRPC. The site id is the NVFlare client's name (``site-0``, ...).

The job's script is a two-line shim that calls :func:`main` (``launch`` writes it):
a script named ``nvflare.py`` in the job's ``custom`` folder, which NVFlare puts on
``sys.path``, would hide the ``nvflare`` package itself.

Settings, as script arguments or environment: ``--sites-dir DIR`` (``DVLA_SITES_DIR``):
the site's state directory is ``DIR/<site id>``; ``--state-dir DIR`` (``DVLA_STATE_DIR``)
names it directly; ``--data REPO`` (``DVLA_DATA``): the site's dataset.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import structlog

from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.site import TaskSite

log = structlog.get_logger("dvla.client")

# How often the in-process Client API looks for the next task (the script's receive) and for
# the script's reply (the executor): NVFlare 2.9 polls both every 0.5 s, so every message
# of the federation protocol waited about half a second on them, the more so for a scope
# in many windows (a 1.1 B round under the simulator in 64 MiB windows: 127 s against 81 s
# in 256 MiB ones). Its executor's interval is a module constant with no setting ("the
# frozen surface deliberately drops the knob"), so it is set where the script runs: in the
# client's job process, beside the executor. A poll is a check of a local flag.
POLL_S = 0.02

# The same keys as runtimes/nvflare/controller.py (client and server never import each other).
TASK_KEY = "dvla_task"
DOWNLOAD_KEY = "dvla_download"
REPLY_KEY = "dvla_reply"
ERROR_KEY = "dvla_error"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="dvla NVFlare site")
    p.add_argument("--sites-dir", default=os.environ.get("DVLA_SITES_DIR"))
    p.add_argument("--state-dir", default=os.environ.get("DVLA_STATE_DIR"))
    p.add_argument("--data", default=os.environ.get("DVLA_DATA") or None)
    return p.parse_args(argv)


def state_dir_for(args: argparse.Namespace, site_id: str) -> Path:
    if args.state_dir:
        return Path(args.state_dir)
    if args.sites_dir:
        return Path(args.sites_dir) / site_id
    raise ValueError(
        "the NVFlare site needs its state directory: script argument --sites-dir DIR "
        "(the site's is DIR/<site id>) or --state-dir DIR, or DVLA_SITES_DIR / DVLA_STATE_DIR"
    )


def _blob(params: dict[str, object], key: str) -> bytes:
    value = params.get(key)
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8 or value.ndim != 1:
        raise ValueError(
            f"the NVFlare message lacks its {key!r} entry (a 1-d uint8 array): "
            "not a decent-vla task"
        )
    return value.tobytes()


def task_of(params: dict[str, object] | None) -> T.Task:
    """The task in a message: the site's own entries, and the round's broadcast if any."""
    params = params or {}
    task = T.unpack(_blob(params, TASK_KEY))
    if DOWNLOAD_KEY in params:
        task["download"] = T.many(T.unpack(_blob(params, DOWNLOAD_KEY)), "download")
    return task


def answer(site: TaskSite, params: dict[str, object] | None) -> tuple[bytes | None, str]:
    """The packed reply to one message, or None and why the site could not give one."""
    try:
        return T.pack(site.handle(task_of(params))), ""
    except Exception as err:  # the server counts the site out of this step
        # The thread must live on: NVFlare does not restart an in-process script, and a
        # dead one fails every later task of the job.
        log.exception("nvflare.task_failed", site=site.site_id)
        return None, f"{type(err).__name__}: {err}"[:2000]


def poll_faster(ctx: object, poll_s: float = POLL_S) -> list[str]:
    """Shorten the in-process Client API's two polls (``POLL_S``); return what was set (an
    NVFlare without one of them keeps its own, and the federation still runs)."""
    done = []
    api = getattr(ctx, "api", None)
    if isinstance(getattr(api, "result_check_interval", None), int | float):
        api.result_check_interval = poll_s  # type: ignore[union-attr]
        done.append("receive")
    try:
        from nvflare.app_common.executors.client_api import in_process_backend
    except ImportError:
        return done
    if isinstance(getattr(in_process_backend, "_RESULT_POLL_INTERVAL", None), int | float):
        in_process_backend._RESULT_POLL_INTERVAL = poll_s
        done.append("result")
    return done


def main(argv: list[str] | None = None) -> int:
    import nvflare.client as flare
    from nvflare.app_common.abstract.fl_model import (
        FLModel,
        ParamsType,
    )

    args = parse_args(argv)
    polls = poll_faster(flare.init())
    site_id = flare.get_site_name()
    site = TaskSite(site_id, state_dir_for(args, site_id), data=args.data)
    log.info(
        "nvflare.site_ready",
        site=site_id,
        state_dir=str(site.state_dir),
        poll_s=POLL_S,
        polls=polls,
    )
    while flare.is_running():
        model = flare.receive()
        if model is None:  # the job ended while we waited
            break
        blob, error = answer(site, model.params)
        if blob is None:
            flare.send(FLModel(params_type=ParamsType.FULL, params={}, meta={ERROR_KEY: error}))
        else:
            params = {REPLY_KEY: np.frombuffer(blob, np.uint8)}
            flare.send(FLModel(params_type=ParamsType.FULL, params=params))
    return 0
