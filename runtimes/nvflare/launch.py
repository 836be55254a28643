"""``decent-vla run`` under ``fl.execution: nvflare``: NVIDIA FLARE carries the rounds.

The job is built with NVFlare's Job API: our controller (``runtimes/nvflare/controller.py``)
on the server, which runs the federation itself, and a Client API script per site
(``runtimes/nvflare/client_script.py``). ``simulator`` (``fl.runtime_mode: simulation``) runs it
in NVFlare's simulator, every site a process of this machine. ``poc``
(``deployment``) runs NVFlare's POC system on loopback: ``nvflare poc prepare`` from a
project file naming our sites and a free port, the server and one client per site
started from their startup kits (``sub_start.sh --once``, so each PID is NVFlare's own
process), the job submitted and watched through the FLARE API, everything stopped by
PID at the end. NVFlare's home (``~/.nvflare``) is the run's own, not the user's.

Either way ``RUN/server`` holds the checkpoints and ``rounds.jsonl`` (``decent-vla report
RUN`` works), ``RUN/sites/SITE`` each site's state, ``RUN/logs`` the logs, and
``RUN/nvflare`` the job, NVFlare's workspace and the POC kits. The run's exit code is the
federation's own verdict, which the controller records in the server's state directory.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import structlog
import yaml

from dvla.common import exitcodes
from dvla.common.atomic import write_bytes_atomic
from dvla.common.config import ExperimentConfig, load_config
from dvla.common.diskfull import disk_full, disk_full_message
from dvla.common.logs import configure_logging
from dvla.common.partition import experiment_sites
from dvla.common.supervisor import Supervisor, listening
from dvla.runtimes import verdict as verdict_file

log = structlog.get_logger("dvla.run")

MODES = {"simulator": "simulator", "simulation": "simulator", "poc": "poc", "deployment": "poc"}
JOB_NAME = "dvla"
SERVER = "localhost"  # the POC server's participant name (see poc_project)
ADMIN = "admin@nvidia.com"  # the POC project's admin, who submits the job
# The job's Client API script. Not runtimes/nvflare/client_script.py itself: NVFlare puts the
# job's custom folder on sys.path, where a file named nvflare.py hides the package.
SHIM = "dvla_nvflare_site.py"
TASK_REQUEST_INTERVAL_S = 0.2
SHIM_TEXT = "from dvla.runtimes.nvflare.client_script import main\n\nmain()\n"


class NvflareRunError(RuntimeError):
    pass


# ------------------------------------------------------------------------------ the job
def _job_config_class() -> type:
    from nvflare.job_config.fed_job_config import FedJobConfig

    class InstalledAppJobConfig(FedJobConfig):
        """FedJobConfig that leaves installed app packages alone.

        NVFlare 2.9.0 checks that a component's file path spells its module before it
        skips app packages (which it does not copy into the job). An editable install of
        decent-vla maps ``dvla.runtimes`` to ``runtimes/``, so that check refuses our
        controller; this skips app packages first, as the check was meant to.
        """

        def _get_custom_file(self, custom_dir: str, module: str, *args: Any, **kw: Any) -> Any:
            if module.split(".")[0] in self.app_packages:
                return None
            return super()._get_custom_file(custom_dir, module, *args, **kw)

    return InstalledAppJobConfig


def build_job(
    run_dir: Path, sites: list[str], bootstrap_site: str | None, data: str | None
) -> Path:
    """Export the job to ``run_dir/nvflare/jobs``; its folder."""
    from nvflare.job_config.api import FedJob
    from nvflare.job_config.script_runner import FrameworkType, ScriptRunner

    from dvla.runtimes.nvflare.controller import DvlaController

    base = run_dir / "nvflare"
    base.mkdir(parents=True, exist_ok=True)
    shim = base / SHIM
    write_bytes_atomic(shim, SHIM_TEXT.encode())
    job = FedJob(name=JOB_NAME, min_clients=len(sites))
    job.job = _job_config_class()(job_name=JOB_NAME, min_clients=len(sites))
    job.set_app_packages(["dvla"])
    part = run_dir / "partition.json"
    controller = DvlaController(
        config_path=str(run_dir / "config.yaml"),
        state_dir=str(run_dir / "server"),
        sites=sites,
        partition=str(part) if part.exists() else "",
        bootstrap_site=bootstrap_site or "",
    )
    job.to_server(controller)
    # A site with no task asks again after this long (NVFlare's default: 2 s), which
    # is the latency of every exchange: a round is two (its plan out, its upload back).
    job.to_server({"server": {"task_request_interval": TASK_REQUEST_INTERVAL_S}})
    args = ["--sites-dir", str(run_dir / "sites"), *(["--data", data] if data else [])]
    for sid in sites:
        # NUMPY: the Client API hands the script our uint8 arrays as they came.
        runner = ScriptRunner(
            script=str(shim), script_args=shlex.join(args), framework=FrameworkType.NUMPY
        )
        job.to(runner, sid)
    job.export_job(str(base / "jobs"))
    return base / "jobs" / JOB_NAME


def _env(home: Path | None = None) -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # NVFlare's start scripts and job processes run `python3`: this environment's.
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(k, "1")
    if home is not None:
        env["HOME"] = str(home)  # NVFlare keeps its startup-kit registry in ~/.nvflare
    return env


def _procs(run_dir: Path) -> Supervisor:
    """The processes this run starts, each in its own session, stopped on exit with its
    tree and session by PID (NVFlare's job processes, and the simulator's sites, each sit
    in a session of their own), sites before the server they would redial."""
    return Supervisor(run_dir / "logs", prefix="nvflare-", label="NVFlare", events="nvflare")


# ---------------------------------------------------------------------------- simulator
def simulate(run_dir: Path, job: Path, sites: list[str], timeout_s: float | None) -> None:
    """The job in NVFlare's simulator: what ``FedJob.simulator_run`` starts, with our log
    and our PID. One thread per site, so every site keeps its process and trains at once."""
    env = _env()
    workspace = run_dir / "nvflare" / "simulator"
    argv = [sys.executable, "-m", "nvflare.private.fed.app.simulator.simulator", str(job)]
    argv += ["-w", str(workspace), "-c", ",".join(sites), "-t", str(len(sites))]
    with _procs(run_dir) as procs:
        p = procs.spawn("simulator", argv, env=env, cwd=run_dir / "nvflare")
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise NvflareRunError(f"the NVFlare simulator ran past {timeout_s} s") from None
        log.info("nvflare.simulator_exited", code=p.returncode)


# ---------------------------------------------------------------------------------- POC
def free_port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as s:
        port: int = s.getsockname()[1]
        return port


def poc_project(sites: list[str], port: int) -> dict[str, Any]:
    """The POC project: the sites by our names, the server's one port a free one."""
    people = [("admin@nvidia.com", "project_admin")]
    return {
        "api_version": 3,
        "name": JOB_NAME,
        "description": "decent-vla on NVFlare POC (loopback)",
        "participants": [
            {
                # The server listens on the host of its own name: named localhost it binds
                # 127.0.0.1 only (named anything else, every interface).
                "name": SERVER,
                "type": "server",
                "org": "nvidia",
                "default_host": "localhost",
                "fed_learn_port": port,
                "admin_port": port,
            },
            *({"name": n, "type": "admin", "org": "nvidia", "role": r} for n, r in people),
            *({"name": s, "type": "client", "org": "nvidia"} for s in sites),
        ],
        "builders": [
            {
                "path": "nvflare.lighter.impl.workspace.WorkspaceBuilder",
                "args": {"template_file": ["master_template.yml"]},
            },
            {
                "path": "nvflare.lighter.impl.static_file.StaticFileBuilder",
                "args": {"config_folder": "config"},
            },
            {"path": "nvflare.lighter.impl.cert.CertBuilder"},
            {"path": "nvflare.lighter.impl.signature.SignatureBuilder"},
        ],
    }


def allow_controller(resources: Path) -> None:
    """Let the POC server build our controller: a secure NVFlare server builds only the
    classes its operator lists (``class_allow_list`` in its ``local/resources.json``)."""
    import json

    from dvla.runtimes.nvflare.controller import DvlaController

    path = f"{DvlaController.__module__}.{DvlaController.__name__}"
    conf = json.loads(resources.read_text())
    allowed = conf.setdefault("class_allow_list", [])
    if path not in allowed:
        allowed.append(path)
    write_bytes_atomic(resources, json.dumps(conf, indent=2).encode())


def prepare_poc(run_dir: Path, sites: list[str]) -> tuple[dict[str, str], Path, int]:
    """``nvflare poc prepare`` of our project in the run's own NVFlare home; the
    environment for the POC's processes, the startup kits' folder and the server's port."""
    base = run_dir / "nvflare"
    home, workspace = base / "home", base / "poc"
    home.mkdir(parents=True, exist_ok=True)
    env = dict(_env(home), NVFLARE_POC_WORKSPACE=str(workspace))
    port = free_port()
    project = base / "project.yml"
    write_bytes_atomic(project, yaml.safe_dump(poc_project(sites, port)).encode())
    nvflare = str(Path(sys.executable).parent / "nvflare")
    with open(run_dir / "logs" / "nvflare-poc-prepare.log", "ab") as f:
        subprocess.run(
            [nvflare, "poc", "prepare", "-i", str(project), "--force"],
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            check=True,
            timeout=300,
        )
    kits = workspace / JOB_NAME / "prod_00"
    allow_controller(kits / SERVER / "local" / "resources.json")
    return env, kits, port


class _JobWatch:
    """The FLARE API's job monitor callback: whether to keep waiting for the job.

    The server's exit ends the run; a site's does not (the federation goes on by quorum
    without it). Once our controller has recorded its verdict the job has nothing left
    to do for us: NVFlare may still be ending it at a dead client, so after
    ``linger_s`` the wait ends and the processes are stopped."""

    def __init__(self, procs: Supervisor, state_dir: Path, linger_s: float = 30.0) -> None:
        self.procs, self.state_dir, self.linger_s = procs, state_dir, linger_s
        self.gone: set[str] = set()
        self.verdict_at: float | None = None

    def __call__(self, _session: object, job_id: str, _meta: object, *_: object) -> bool:
        from dvla.runtimes.nvflare.controller import read_outcome

        for child in self.procs.children:
            if child.alive() or child.name in self.gone:
                continue
            if child.name == "server":  # the POC server, as poc() starts it
                raise NvflareRunError(f"the NVFlare server exited with code {child.returncode}")
            self.gone.add(child.name)
            log.warning("nvflare.site_exited", site=child.name, code=child.returncode)
        if self.verdict_at is None and read_outcome(self.state_dir) is not None:
            self.verdict_at = time.monotonic()
        if self.verdict_at is not None and time.monotonic() - self.verdict_at > self.linger_s:
            log.warning("nvflare.job_lingering", job_id=job_id, linger_s=self.linger_s)
            return False
        return True


def poc(run_dir: Path, job: Path, sites: list[str], timeout_s: float | None) -> None:
    """The job on a POC system of this machine: the server and a client per site from
    their startup kits, the job submitted as the project admin and waited for."""
    from nvflare.fuel.flare_api.api_spec import MonitorReturnCode
    from nvflare.fuel.flare_api.flare_api import new_secure_session

    env, kits, port = prepare_poc(run_dir, sites)
    # NVFlare offers no ready file: its port and its admin's view are polled, every 0.5 s;
    # a started process that exits meanwhile, or the deadline, ends the wait.
    with _procs(run_dir) as procs:
        start = ["bash", "startup/sub_start.sh", "--once"]
        procs.spawn("server", start, env=env, cwd=kits / SERVER)
        listen = f"the NVFlare server listening on {port}"
        procs.wait_for(listen, lambda: listening(port), 120, poll_s=0.5)
        for sid in sites:
            procs.spawn(sid, start, env=env, cwd=kits / sid)
        sess = new_secure_session(ADMIN, str(kits / ADMIN), timeout=60)
        try:

            def joined() -> bool:
                return set(sites) <= {c.name for c in sess.get_system_info().client_info}

            procs.wait_for(f"every site ({', '.join(sites)}) joining", joined, 120, poll_s=0.5)
            job_id = sess.submit_job(str(job))
            log.info("nvflare.job_submitted", job_id=job_id, port=port)
            watch = _JobWatch(procs, run_dir / "server")
            rc, meta = sess.monitor_job_and_return_job_meta(
                job_id, timeout=timeout_s or 0.0, poll_interval=1.0, cb=watch
            )
            if rc == MonitorReturnCode.TIMEOUT:
                raise NvflareRunError(f"the NVFlare job ran past {timeout_s} s")
            status = (meta or {}).get("status", "still running: the verdict is recorded")
            log.info("nvflare.job_ended", job_id=job_id, status=status)
        finally:
            sess.close()


# ----------------------------------------------------------------------------- the run
def _config(exp_path_or_config: str | Path | ExperimentConfig, run_dir: Path) -> ExperimentConfig:
    """The experiment, written to ``run_dir/config.yaml`` (the controller loads it there)."""
    if isinstance(exp_path_or_config, ExperimentConfig):
        exp = exp_path_or_config
    else:
        exp = load_config(Path(exp_path_or_config))
    path = run_dir / "config.yaml"
    if path.exists():
        if load_config(path).config_hash() != exp.config_hash():
            raise NvflareRunError(f"{path} holds another experiment; use a new run directory")
        return exp
    run_dir.mkdir(parents=True, exist_ok=True)
    dump = yaml.safe_dump(exp.model_dump(mode="json"), sort_keys=False)
    write_bytes_atomic(path, dump.encode())
    return exp


def verdict(run_dir: Path) -> int:
    """The federation's own verdict (recorded by the controller) as an exit code."""
    from dvla.runtimes.nvflare.controller import read_outcome

    outcome = read_outcome(run_dir / "server")
    if outcome is None:
        log.error("nvflare.no_outcome", state_dir=str(run_dir / "server"))
        return exitcodes.FAILURE
    if outcome.get("disk_full"):  # its state directory is full: not restarted
        log.error("nvflare.disk_full", reason=outcome["disk_full"])
        print(f"nvflare: the federation stopped: {outcome['disk_full']}", file=sys.stderr)
        return exitcodes.CHECKPOINT_FAILED
    if outcome.get("failed"):
        log.error("nvflare.federation_failed", reason=outcome["failed"])
        print(f"nvflare: the federation cannot go on: {outcome['failed']}", file=sys.stderr)
        return exitcodes.UNREACHABLE
    if not outcome.get("done"):
        log.error("nvflare.federation_incomplete", reason=outcome.get("reason"))
        print(f"nvflare: the federation ended early: {outcome.get('reason')}", file=sys.stderr)
        return exitcodes.INTERRUPTED
    return exitcodes.OK


def run_nvflare(
    exp_path_or_config: str | Path | ExperimentConfig,
    run_dir: Path,
    mode: str = "simulator",
    *,
    sites: list[str] | None = None,
    bootstrap_site: str | None = None,
    data: str | None = None,
    timeout_s: float | None = None,
) -> int:
    """Run the experiment on NVFlare (``mode``: simulator or poc); the exit code."""
    if mode not in MODES:
        raise ValueError(f"unknown NVFlare mode {mode!r}; valid: {', '.join(MODES)}")
    run_dir = Path(run_dir).resolve()  # NVFlare's processes change their directory
    exp = _config(exp_path_or_config, run_dir)
    sites = sites or experiment_sites(exp)
    data = data or exp.data.repo_id
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    (run_dir / "server").mkdir(parents=True, exist_ok=True)
    from dvla.runtimes.nvflare.controller import OUTCOME_FILE

    # This run's verdict only, its space kept for a full disk (runtimes/verdict.py).
    verdict_file.reserve(run_dir / "server" / OUTCOME_FILE)
    job = build_job(run_dir, sites, bootstrap_site, data)
    t0 = time.monotonic()
    if MODES[mode] == "simulator":
        simulate(run_dir, job, sites, timeout_s)
    else:
        poc(run_dir, job, sites, timeout_s)
    log.info("nvflare.done", mode=MODES[mode], wall_s=round(time.monotonic() - t0, 3))
    return verdict(run_dir)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dvla.runtimes.nvflare.launch")
    p.add_argument("mode", choices=sorted(MODES))
    p.add_argument("--out", required=True, help="the run directory (decent-vla run --out)")
    p.add_argument("--config", default=None, help="the experiment (default: OUT/config.yaml)")
    p.add_argument("--site", action="append", default=None, help="a site id (repeat)")
    p.add_argument("--bootstrap-site", default=None)
    p.add_argument("--data", default=None)
    p.add_argument("--timeout-s", type=float, default=None)
    a = p.parse_args(argv)
    configure_logging("info", json_logs=True)
    out = Path(a.out)

    def on_term(signum: int, _frame: object) -> None:
        # `decent-vla run` stops us with SIGTERM; NVFlare's processes sit in sessions of
        # their own, so they go only if the finally blocks that stop them run.
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        return run_nvflare(
            a.config or out / "config.yaml",
            out,
            a.mode,
            sites=a.site,
            bootstrap_site=a.bootstrap_site,
            data=a.data,
            timeout_s=a.timeout_s,
        )
    except KeyboardInterrupt:
        print("nvflare: interrupted; NVFlare's processes were stopped", file=sys.stderr)
        return exitcodes.INTERRUPTED
    except (RuntimeError, OSError, ValueError, subprocess.SubprocessError) as err:
        full = disk_full(err)
        if full is not None:
            print(f"nvflare: {disk_full_message(full, out / 'server')}", file=sys.stderr)
            return exitcodes.CHECKPOINT_FAILED
        print(f"nvflare: {err}", file=sys.stderr)
        return exitcodes.FAILURE


if __name__ == "__main__":
    sys.exit(main())
