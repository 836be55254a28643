"""The server's side under NVIDIA FLARE (``fl.execution: nvflare``): one controller, our rounds.

NVFlare runs a job's server app and hands its workflow a thread; :class:`DvlaController`
spends that thread in :func:`dvla.runtimes.push.server.run_federation`, the same federation,
strategies, fp32 master, checkpoints and ``rounds.jsonl`` that ``dvla-server`` keeps. NVFlare
decides nothing: no persistor, no aggregator, no round loop of its own. It only carries
each task to the NVFlare client of the site's name and brings the reply back.

A task travels as the one blob of ``runtimes/push/tasks.py``'s :func:`pack` in an ``FLModel``'s
params, a single ``numpy.uint8`` array: FOBS serializes an array as its raw buffer, so the
bf16 chunks cross as they are (no fp32 copy, no pickle of our objects). Each site gets its
own NVFlare task (its own session and plan), all of a step's tasks scheduled before any is
waited on, so sites train at once. The tasks are ``send`` tasks to one target: a broadcast
task would deep-copy its data once more before the first client takes it.

The client side is ``runtimes/nvflare/client_script.py``; the job is built by
``runtimes/nvflare/launch.py``.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from nvflare.apis.client import Client
from nvflare.apis.controller_spec import ClientTask, SendOrder, Task, TaskCompletionStatus
from nvflare.apis.fl_constant import ReturnCode
from nvflare.apis.fl_context import FLContext
from nvflare.apis.impl.controller import Controller
from nvflare.apis.shareable import Shareable
from nvflare.apis.signal import Signal
from nvflare.app_common.abstract.fl_model import FLModel, ParamsType
from nvflare.app_common.utils.fl_model_utils import FLModelUtils

from dvla.common.config import load_config
from dvla.common.diskfull import disk_full, disk_full_message
from dvla.runtimes import verdict
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import FederationFailed, SiteGone, run_federation

log = structlog.get_logger("dvla.server")

# The NVFlare task name, and where a blob sits in the FLModel (runtimes/nvflare/client_script.py
# reads and writes the same keys; tests/runtimes/test_nvflare.py checks they agree).
TASK_NAME = "dvla"
TASK_KEY = "dvla_task"  # params entry: the task, tasks.pack'ed, as a uint8 array
# params entry: the task's "download" (the round's broadcast), packed on its own: the
# bytes are the same for every site of a round, so all their tasks share one array.
DOWNLOAD_KEY = "dvla_download"
REPLY_KEY = "dvla_reply"  # params entry: the reply, likewise
ERROR_KEY = "dvla_error"  # meta entry: why the site could not answer (no reply then)
OUTCOME_FILE = "nvflare_outcome.json"  # in the state dir: how run_federation ended


class NvflareAborted(RuntimeError):
    """NVFlare aborted the job (abort_job, a fatal error, or the end of the simulation)."""


def blob_model(key: str, blob: bytes) -> FLModel:
    """An FLModel holding ``blob`` as one uint8 array (a view of it: no copy here)."""
    return FLModel(params_type=ParamsType.FULL, params={key: np.frombuffer(blob, np.uint8)})


def task_params(tasks: dict[str, T.Task]) -> dict[str, dict[str, np.ndarray]]:
    """Each site's FLModel params: its own entries in one array, its broadcast in another
    that every site with the same broadcast shares (one copy in memory, not one a site)."""
    shared: list[tuple[list[bytes], np.ndarray]] = []

    def broadcast(chunks: list[bytes]) -> np.ndarray:
        for seen, arr in shared:
            if seen == chunks:
                return arr
        arr = np.frombuffer(T.pack({"download": chunks}), np.uint8)
        shared.append((chunks, arr))
        return arr

    out = {}
    for site, task in tasks.items():
        own = {k: v for k, v in task.items() if k != "download"}
        params = {TASK_KEY: np.frombuffer(T.pack(own), np.uint8)}
        if "download" in task:
            params[DOWNLOAD_KEY] = broadcast(T.many(task, "download"))
        out[site] = params
    return out


def model_blob(model: FLModel, key: str) -> bytes:
    value = (model.params or {}).get(key)
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8 or value.ndim != 1:
        raise ValueError(
            f"NVFlare message lacks its {key!r} entry (a 1-d uint8 array); "
            f"it has {sorted(model.params or {})}"
        )
    return value.tobytes()


def reply_of(site: str, result: Shareable | None) -> T.Task | BaseException:
    """The site's reply in an NVFlare result, or the exception standing for it."""
    if result is None:
        return RuntimeError(f"NVFlare brought no result from {site}")
    rc = result.get_return_code(ReturnCode.OK)
    if rc != ReturnCode.OK:
        return RuntimeError(f"NVFlare client {site} returned {rc}")
    try:
        model = FLModelUtils.from_shareable(result)
        error = (model.meta or {}).get(ERROR_KEY)
        if error:
            return RuntimeError(f"site {site} failed its task: {error}")
        return T.unpack(model_blob(model, REPLY_KEY))
    except ValueError as err:
        return err


class DvlaController(Controller):
    """An NVFlare workflow that runs one decent-vla experiment to its end.

    The arguments are what the job's ``config_fed_server.json`` carries (strings and
    numbers: FedJob serializes constructor arguments from the attributes of their names).
    """

    def __init__(
        self,
        config_path: str,
        state_dir: str,
        sites: list[str],
        partition: str = "",
        bootstrap_site: str = "",
        task_timeout_s: int = 0,
    ) -> None:
        super().__init__(task_check_period=0.1)
        self.config_path = config_path
        self.state_dir = state_dir
        self.sites = list(sites)
        self.partition = partition
        self.bootstrap_site = bootstrap_site
        # 0: a task waits for its site as long as a round is open (fl.round_timeout_s).
        # NVFlare's own dead-client check misses a client killed with its parent (no
        # report comes; the heartbeat timeout is 10 min): without a bound, one dead site
        # would hold the federation forever.
        self.task_timeout_s = task_timeout_s
        self._round_timeout_s = 0

    # ------------------------------------------------------------ Controller contract
    def start_controller(self, fl_ctx: FLContext) -> None:
        return None

    def stop_controller(self, fl_ctx: FLContext) -> None:
        return None

    def process_result_of_unknown_task(
        self,
        client: Client,
        task_name: str,
        client_task_id: str,
        result: Shareable,
        fl_ctx: FLContext,
    ) -> None:
        # A reply to a task whose wait has ended (a timeout): the driver already counted
        # the site out of that step, and the round state refuses a late upload anyway.
        log.warning("nvflare.late_result", site=client.name, task=task_name, id=client_task_id)

    def control_flow(self, abort_signal: Signal, fl_ctx: FLContext) -> None:
        state_dir = Path(self.state_dir)
        t0 = time.monotonic()
        failed: dict[str, str] = {}  # why the launch exits 5 ("failed") or 6 ("disk_full")
        try:
            exp = load_config(self.config_path)
            self._round_timeout_s = math.ceil(exp.fl.round_timeout_s)
            outcome = run_federation(
                exp,
                state_dir,
                self.sites,
                lambda tasks: self._exchange(tasks, abort_signal, fl_ctx),
                runtime="nvflare",
                partition=Path(self.partition) if self.partition else None,
                bootstrap_site=self.bootstrap_site or None,
            )
            done, reason = outcome.done, outcome.reason
        except FederationFailed as err:  # too few sites left
            done, reason, failed = False, str(err), {"failed": str(err)}
        except Exception as err:  # NVFlare would only log it; we record it
            done, reason = False, f"{type(err).__name__}: {err}"
            full = disk_full(err)  # a checkpoint, the round log, a spool, the metrics file
            if full is not None:
                failed = {"disk_full": disk_full_message(full, state_dir)}
            else:
                log.exception("nvflare.federation_failed")
        record = {"done": done, "reason": reason, "wall_s": round(time.monotonic() - t0, 3)}
        verdict.record(state_dir / OUTCOME_FILE, record | failed)
        if not done:
            self.system_panic(f"decent-vla federation ended early: {reason}", fl_ctx)

    # -------------------------------------------------------------------- the carrier
    def _exchange(
        self, tasks: dict[str, T.Task], abort_signal: Signal, fl_ctx: FLContext
    ) -> dict[str, T.Task | BaseException]:
        """run_federation's ``send``: every task out at once, then every reply back."""
        if abort_signal.triggered:
            raise NvflareAborted("NVFlare aborted the job")
        replies: dict[str, T.Task | BaseException] = {}
        lock = threading.Lock()

        def received(client_task: ClientTask, fl_ctx: FLContext) -> None:
            site = client_task.client.name
            reply = reply_of(site, client_task.result)
            client_task.result = None  # the reply is ours now; NVFlare need not hold it
            with lock:
                replies[site] = reply

        pending: dict[str, Task] = {}
        for site, params in task_params(tasks).items():
            data = FLModelUtils.to_shareable(FLModel(params_type=ParamsType.FULL, params=params))
            pending[site] = Task(
                name=TASK_NAME,
                data=data,
                timeout=self.task_timeout_s or self._round_timeout_s,
                result_received_cb=received,
            )
            self.send(pending[site], fl_ctx, targets=[site], send_order=SendOrder.ANY)
        # What the communicator's wait_for_task does, for all of them: a task ends (its
        # completion_status set) only after its result callback has run.
        while any(t.completion_status is None for t in pending.values()):
            if abort_signal.triggered:
                self.cancel_all_tasks(fl_ctx=fl_ctx)
                raise NvflareAborted("NVFlare aborted the job while sites had tasks out")
            time.sleep(self._task_check_period)
        with lock:
            for site, t in pending.items():
                if site in replies:
                    continue
                status = t.completion_status
                if status in (TaskCompletionStatus.TIMEOUT, TaskCompletionStatus.CLIENT_DEAD):
                    replies[site] = SiteGone(
                        f"NVFlare client {site} gave no reply ({status.value}; the task's "
                        f"timeout is {t.timeout} s, fl.round_timeout_s)"
                    )
                else:
                    replies[site] = TimeoutError(
                        f"NVFlare ended {site}'s task without a reply ({status})"
                    )
            return dict(replies)


def read_outcome(state_dir: Path) -> dict[str, Any] | None:
    """What the controller recorded at the end of its run; None when it recorded nothing
    (or only the launch's placeholder: runtimes/verdict.py)."""
    return verdict.read(state_dir / OUTCOME_FILE)
