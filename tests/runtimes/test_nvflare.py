"""One experiment file, run by our own runtime and by NVIDIA FLARE, ends in the same master.

Under NVFlare our controller runs the federation (runtimes/push/server.py) and each NVFlare client
answers with the unchanged site daemon (runtimes/push/site.py): the deltas are the bytes a site
sends over gRPC and the fold is ours, so the final fp32 master must be bit-identical and
rounds.jsonl must hold the same per-round figures (timings aside). The local reference is
a real `decent-vla run`; NVFlare runs in its simulator (run_nvflare) and as a POC system
on 127.0.0.1 (the `python -m dvla.runtimes.nvflare.launch` the launcher starts).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from dvla.runtimes.push import parts
from tests.procs import child_env, decent_vla
from tests.runtimes.equivalence import experiment, figures, master, split_messages, tails

pytest.importorskip("nvflare", reason="NVIDIA FLARE is the .[nvflare] extra (make install has it)")


def test_both_ends_read_the_same_message() -> None:
    """The server's task blob is what the site script reads, and back (no NVFlare run)."""
    from nvflare.apis.fl_constant import ReturnCode
    from nvflare.apis.shareable import make_reply
    from nvflare.app_common.abstract.fl_model import FLModel, ParamsType
    from nvflare.app_common.utils.fl_model_utils import FLModelUtils

    from dvla.runtimes.nvflare import client_script as site
    from dvla.runtimes.nvflare import controller as server
    from dvla.runtimes.push import tasks as T

    keys = ("TASK_KEY", "DOWNLOAD_KEY", "REPLY_KEY", "ERROR_KEY")
    assert [getattr(site, k) for k in keys] == [getattr(server, k) for k in keys]
    chunks = [b"\x00\xff" * 3000, b""]
    tasks: dict[str, T.Task] = {
        "site-0": {"kind": T.WORK, "download": chunks, "session": b"s0", "wait": b"w"},
        "site-1": {"kind": T.WORK, "download": list(chunks), "session": b"s1", "wait": b"w"},
        "site-2": {"kind": T.JOIN, "experiment": b"e"},
    }
    params = server.task_params(tasks)
    # The round's broadcast is one array for the sites that get the same bytes.
    assert params["site-0"][server.DOWNLOAD_KEY] is params["site-1"][server.DOWNLOAD_KEY]
    assert server.DOWNLOAD_KEY not in params["site-2"]
    for sid, task in tasks.items():
        model = FLModel(params_type=ParamsType.FULL, params=params[sid])
        sent = FLModelUtils.from_shareable(FLModelUtils.to_shareable(model))
        assert all(a.dtype == np.uint8 for a in sent.params.values())  # raw bytes, no upcast
        assert site.task_of(sent.params) == task

    reply: T.Task = {"upload": [b"a", b"bc"]}
    back = FLModelUtils.to_shareable(server.blob_model(server.REPLY_KEY, T.pack(reply)))
    assert server.reply_of("site-0", back) == reply
    failed = FLModelUtils.to_shareable(FLModel(params={}, meta={server.ERROR_KEY: "boom"}))
    err = server.reply_of("site-0", failed)
    assert isinstance(err, RuntimeError) and "boom" in str(err)
    assert isinstance(
        server.reply_of("site-1", make_reply(ReturnCode.EXECUTION_EXCEPTION)), Exception
    )
    with pytest.raises(ValueError, match="not a decent-vla task"):
        site.task_of({"other": np.zeros(3, np.uint8)})


def test_the_site_script_shortens_the_client_apis_polls(monkeypatch: pytest.MonkeyPatch) -> None:
    """NVFlare's in-process Client API polls every 0.5 s for the next task and for the
    reply: the script sets both to POLL_S, on the API object NVFlare 2.9 builds and on its
    executor's module constant (restored after the test)."""
    from types import SimpleNamespace

    from nvflare.app_common.executors.client_api import in_process_backend
    from nvflare.client.in_process.api import InProcessClientAPI

    from dvla.runtimes.nvflare import client_script as site

    monkeypatch.setattr(in_process_backend, "_RESULT_POLL_INTERVAL", 0.5)
    api = InProcessClientAPI(task_metadata={}, result_check_interval=0.5)
    assert site.poll_faster(SimpleNamespace(api=api)) == ["receive", "result"]
    assert api.result_check_interval == in_process_backend._RESULT_POLL_INTERVAL == site.POLL_S
    # An API without the setting (another client API type) keeps its own.
    assert site.poll_faster(SimpleNamespace(api=object())) == ["result"]


@pytest.mark.loopback
# FedAvg's equivalence in make test; FedAdam's through the launcher in make
# test-runtimes, which CI runs too.
@pytest.mark.parametrize(
    ("strategy", "via"),
    [
        ({"name": "fedavg"}, "api"),
        pytest.param(
            {"name": "fedadam", "lr": 0.05}, "decent-vla run", marks=pytest.mark.runtimes_slow
        ),
    ],
    ids=["fedavg", "fedadam"],
)
def test_nvflare_simulator_matches_local(
    tmp_path: Path,
    strategy: dict[str, Any],
    via: str,
    local_run: Callable[[dict[str, Any]], Path],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """FedAvg through run_nvflare itself, FedAdam through `decent-vla run` (the launcher
    starts dvla.runtimes.nvflare.launch as the run's one child process). With a message
    budget of 4 KiB: the scope goes in several NVFlare tasks each way
    (runtimes/push/parts.py), and nothing else changes."""
    from dvla.runtimes.nvflare.launch import run_nvflare

    local = local_run(strategy)
    monkeypatch.setenv(parts.ENV, "4096")
    out = tmp_path / "run-nvflare"
    path = experiment(tmp_path, strategy, "nvflare", "simulation")
    if via == "api":
        rc = run_nvflare(path, out, "simulator", timeout_s=300)
        assert rc == 0, tails(out)
    else:
        r = decent_vla("run", str(path), "--out", str(out))
        assert r.returncode == 0, r.stdout + r.stderr + tails(out)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["completed"] and summary["rounds_completed"] == 3
    assert master(out) == master(local)
    assert figures(out) == figures(local)
    assert len(figures(local)) == 3
    assert json.loads((out / "server" / "nvflare_outcome.json").read_text())["done"]
    assert sorted(p.name for p in (out / "sites").iterdir()) == ["site-0", "site-1"]
    sent = split_messages(out)
    assert sent["part"] == 6 and sent["pull"] > 0, sent


# A POC server and two clients (about 30 s): in make test-runtimes, beside the POC's
# faults; make test keeps the simulator's equivalence.
@pytest.mark.loopback
@pytest.mark.runtimes_slow
def test_nvflare_poc_matches_local(
    tmp_path: Path, local_run: Callable[[dict[str, Any]], Path]
) -> None:
    strategy = {"name": "fedavg"}
    local = local_run(strategy)
    out = tmp_path / "run-nvflare-poc"
    path = experiment(tmp_path, strategy, "nvflare", "deployment")
    argv = [sys.executable, "-m", "dvla.runtimes.nvflare.launch", "deployment"]
    argv += ["--out", str(out), "--config", str(path), "--timeout-s", "300"]
    r = subprocess.run(
        argv, capture_output=True, text=True, env=child_env(), timeout=500, stdin=subprocess.DEVNULL
    )
    assert r.returncode == 0, r.stderr[-4000:] + tails(out)
    assert master(out) == master(local)
    assert figures(out) == figures(local)
    events = [json.loads(x) for x in r.stderr.splitlines() if x.startswith('{"')]
    started = {e["process"]: e["pid"] for e in events if e.get("event") == "nvflare.started"}
    stopped = {e["process"]: e["pid"] for e in events if e.get("event") == "nvflare.stopped"}
    assert started == stopped and sorted(started) == ["server", "site-0", "site-1"]
    for pid in started.values():  # stopped by PID: none of them is left
        assert not Path(f"/proc/{pid}").exists() or _zombie(pid)
    # The POC system listened on a free port of loopback, named in the project it made.
    project = yaml.safe_load((out / "nvflare" / "project.yml").read_text())
    port = project["participants"][0]["fed_learn_port"]
    assert port != 8002 and any(e.get("port") == port for e in events)
    # NVFlare's startup-kit registry went to the run's own home, not the user's.
    assert (out / "nvflare" / "home" / ".nvflare" / "config.conf").is_file()


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True
