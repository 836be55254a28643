"""`decent-vla run`: one experiment file, a server and its sites on this machine.

The launcher only starts processes and watches them: the server and each site are the
same `dvla-server` / `dvla-client` daemons an operator runs by hand, so a local run and a
multi-site deployment exercise the same code. Everything a run produces lands in its run
directory; `--resume` restarts the daemons on the same state directories.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import structlog
import yaml

from dvla.common import exitcodes, plugins
from dvla.common.atomic import write_bytes_atomic, write_json_atomic
from dvla.common.config import (
    ConfigError,
    ExperimentConfig,
    LerobotBackendConfig,
    NumpyBackendConfig,
    load_config,
)
from dvla.common.diskfull import disk_full, disk_full_message, exit_after_cleanup
from dvla.common.logs import configure_logging
from dvla.common.partition import PartitionManifest
from dvla.common.runtimes import require_runtime
from dvla.common.state_layout import MASTER_FILE, StateLayout
from dvla.common.supervisor import Child, Supervisor
from dvla.experiment.outcome import (
    Ended,
    RunFailed,
    SiteFailures,
    child_code,
    first_failed,
    run_exit,
)
from dvla.experiment.pin import pin_run
from dvla.experiment.plan import Plan, format_plan, make_plan
from dvla.experiment.progress import Progress

log = structlog.get_logger("dvla.run")


class RunError(RuntimeError):
    pass


# Seconds a site's failure waits before it is noted while others run: sites that fail
# together (a backbone missing from every site's cache) end the run in one line.
FAILURE_NOTE_HOLD_S = 10.0
# The plugins a run started with (common/plugins.py Plugin.record), in its directory.
PLUGINS_FILE = "plugins.json"


def tool_log(out: Path) -> Path:
    """The ``decent-vla`` process's own log in a run directory, beside the daemons' logs."""
    return out / "logs" / "decent-vla.log"


def _bin(name: str) -> str:
    here = Path(sys.executable).parent
    return shutil.which(name, path=str(here)) or shutil.which(name) or name


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    # Each process gets one BLAS thread: on few shared cores, more threads per process
    # make step times swing by 100x (measured: 0.04 s to 5 s).
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(k, "1")
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("TOKENIZERS_PARALLELISM", "false")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _chunking_hint(exp: ExperimentConfig, out: Path) -> str:
    """Why the same file may resolve otherwise than when the run started: an unset
    transfer.chunk_size_bytes is sized from the sites (common/link_sizing.py), where an
    earlier version cut every stream in 4 MiB."""
    try:
        started = yaml.safe_load((out / "config.yaml").read_text())["transfer"]
        was = int(started["chunk_size_bytes"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError):
        return ""
    if not exp.transfer._chunk_sized or was == exp.transfer.chunk_size_bytes:
        return ""
    return (
        f" (its streams were cut in {was}-byte chunks; this file sets no "
        f"transfer.chunk_size_bytes, which is now {exp.transfer.chunk_size_bytes} for its "
        f"{exp.num_clients} sites: set transfer.chunk_size_bytes: {was} to resume the run)"
    )


def prepare_run_dir(exp: ExperimentConfig, config_path: Path, out: Path, resume: bool) -> None:
    stored = out / "config.sha256"
    if resume:
        if not stored.exists():
            raise RunError(
                f"--resume: {out} holds no run (no config.sha256); start it without --resume"
            )
        if stored.read_text().strip() != exp.config_hash():
            raise RunError(
                f"--resume: {config_path} differs from the config {out} was "
                f"started with{_chunking_hint(exp, out)}; resume with the same file, or use "
                "a new --out"
            )
        _check_plugins(out / PLUGINS_FILE, plugins.used_records(exp))
        return
    if stored.exists():
        raise RunError(
            f"{out} already holds a run; pass --resume to carry it on, or choose another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    write_bytes_atomic(
        out / "config.yaml", yaml.safe_dump(exp.model_dump(mode="json"), sort_keys=False).encode()
    )
    write_json_atomic(out / PLUGINS_FILE, plugins.used_records(exp))
    write_bytes_atomic(stored, (exp.config_hash() + "\n").encode())


def _check_plugins(path: Path, installed: list[dict[str, str]]) -> None:
    """A resumed run goes on with the plugin versions it started with (a run of the
    previous version, which wrote no plugins.json, records them now)."""
    if not path.exists():
        write_json_atomic(path, installed)
        return
    started = {(p["kind"], p["name"]): p for p in json.loads(path.read_text())}
    for p in installed:
        was = started.get((p["kind"], p["name"]))
        if was is not None and was != p:
            raise RunError(
                f"--resume: the run started with {p['kind']} {p['name']!r} from "
                f"{was['distribution']} {was['version']}; this environment has "
                f"{p['distribution']} {p['version']}. Install {was['distribution']}=="
                f"{was['version']} to carry it on, or start a new --out"
            )


def _load_or_make_partition(exp: ExperimentConfig, out: Path) -> PartitionManifest | None:
    path = out / "partition.json"
    if path.exists():
        return PartitionManifest.from_json(path.read_text())
    from dvla.experiment.plan import make_partition

    part = make_partition(exp)
    if part is not None:
        write_bytes_atomic(path, part.to_json().encode())
    return part


class Launcher:
    def __init__(
        self, exp: ExperimentConfig, out: Path, plan: Plan, listen: str, tls_dir: str | None = None
    ) -> None:
        self.exp = exp
        self.out = out
        self.plan = plan
        self.listen = listen
        # Each daemon in a session of its own, stopped with its tree (a runtime's launch
        # starts Flower's or NVFlare's processes, some in sessions of their own).
        self.children = Supervisor(out / "logs", grace_s=30)
        self.server: Child | None = None
        self.sites: list[Child] = []
        self.t0 = time.monotonic()
        # Local sites reach the server over loopback in plaintext; a server for remote
        # sites (execution grpc) takes mutual TLS (--tls-dir).
        self.transport = ["--tls-dir", tls_dir] if tls_dir else ["--insecure"]

    def start_server(self, config: Path) -> Child:
        ready = self.out / "server.ready.json"
        d = self.children.spawn(
            "server",
            [
                _bin("dvla-server"),
                "--config",
                str(config),
                "--listen",
                self.listen,
                "--metrics-listen",
                "127.0.0.1:0",
                "--state-dir",
                str(self.out / "server"),
                "--ready-file",
                str(ready),
                *self.transport,
                *self._scope_args(),
                *self._partition_args(),
            ],
            env=child_env(),
            ready_file=ready,
        )
        d.wait_ready(120)
        self.server = d
        return d

    def _scope_args(self) -> list[str]:
        """Local sites are this launcher's own processes: the first seeds the scope unless
        the experiment defines it (server/scope.py). A grpc run pins it first (pin_run)."""
        remote = not plugins.runtime(self.exp.fl.execution).sites_local
        if remote or self.exp.scope_pin is not None:
            return []
        if isinstance(self.exp.backend, NumpyBackendConfig):
            return []
        return ["--bootstrap-site", self.plan.site_ids[0]]

    def start_runtime(self) -> Child:
        """A runtime plugin with a launch module (Flower, NVFlare) carries the rounds: one
        child process runs it (and stops what it starts); RUN/server and RUN/sites fill as
        under local."""
        runtime = self.exp.fl.execution
        spec = plugins.runtime(runtime)
        assert spec.launch is not None, f"runtime {runtime!r} has no launch module"
        mode = self.exp.fl.runtime_mode or spec.modes[0]
        argv = [sys.executable, "-m", spec.launch, mode]
        argv += ["--out", str(self.out)]
        for sid in self.plan.site_ids:
            argv += ["--site", sid]
        argv += self._scope_args()
        if self.exp.data.repo_id:
            argv += ["--data", self.exp.data.repo_id]
        ready = self.out / f"{runtime}.ready.json"
        d = self.children.spawn(runtime, argv, env=child_env(), ready_file=ready)
        self.server = d
        return d

    def _partition_args(self) -> list[str]:
        """The server serves the split: each site, local or remote, trains on its entry."""
        if self.plan.partition is None:
            return []
        return ["--partition", str(self.out / "partition.json")]

    def start_site(self, sid: str) -> Child:
        assert self.server is not None
        ready = self.out / "sites" / f"{sid}.ready.json"
        ready.parent.mkdir(parents=True, exist_ok=True)
        argv = [
            _bin("dvla-client"),
            "--server",
            self.server.ready["grpc_address"],
            "--site-id",
            sid,
            "--state-dir",
            str(self.out / "sites" / sid),
            "--ready-file",
            str(ready),
            "--insecure",
        ]
        source = self.exp.data.source_of(sid)
        if source:
            argv += ["--data", source]
        d = self.children.spawn(sid, argv, env=child_env(), ready_file=ready)
        d.wait_ready(300)
        self.sites.append(d)
        return d

    def stop_all(self) -> None:
        """Every daemon's tree: SIGTERM to all, sites first, and one grace for all."""
        self.children.stop(at_once=True)

    def watch(self, progress: Progress) -> tuple[int, str]:
        """Until the server exits: show progress; a site that fails while others carry on
        is noted in one line; once every site has failed the server is stopped. The run's
        exit code and its one line (experiment/outcome.py)."""
        assert self.server is not None
        failed = SiteFailures(FAILURE_NOTE_HOLD_S)
        stopping = False
        # --- eval hook (issue 6): eval.every_n_rounds > 0 scores each due round's
        # checkpoint in its own process; poll() only pins files and spawns, never waits.
        from dvla.eval.schedule import make_round_evaluator

        evaluator = make_round_evaluator(self.exp, self.out, self.plan.site_ids)
        # --- end eval hook
        while self.server.alive():
            progress.update(self.server, self.sites)
            if evaluator is not None:  # eval hook
                evaluator.poll()
            failed.poll(self.sites, time.monotonic())
            if self.sites and len(failed.ended) == len(self.sites):
                if not stopping:  # the run's one line says it (run_exit)
                    stopping = True
                    self.server.popen.send_signal(signal.SIGTERM)
            else:
                for e in failed.due(time.monotonic()):
                    progress.note(e.describe())
            # A display refresh interval, not synchronisation: state comes from the daemons.
            time.sleep(0.5)
        failed.poll(self.sites, time.monotonic())  # before the stop below ends the others
        progress.update(self.server, self.sites, final=True)
        for s in self.sites:
            try:
                s.wait(timeout=60)
            except subprocess.TimeoutExpired:
                s.popen.terminate()
        rc = self.server.wait()
        if evaluator is not None:  # eval hook: the queued evaluations are the run's score
            evaluator.drain(progress.note)
        server = Ended.of(self.server.name, rc, self.server.log_path)
        every = bool(self.sites) and len(failed.ended) == len(self.sites)
        if not every:  # the failures still held: the run went on without them
            for e in failed.due(float("inf")):
                progress.note(e.describe())
        return run_exit(server, failed.ended, every)


def _summary(exp: ExperimentConfig, out: Path, rc: int, wall_s: float) -> dict[str, Any]:
    rows = []
    p = StateLayout(out / "server").rounds_jsonl
    if p.exists():
        rows = [json.loads(x) for x in p.read_text().splitlines() if x.strip()]
    return {
        "experiment": exp.name,
        "config_sha256": exp.config_hash(),
        "server_exit_code": rc,
        "completed": rc == 0,
        "rounds_completed": len(rows),
        "rounds_planned": exp.fl.rounds,
        "final_train_loss": rows[-1]["train_loss"] if rows else None,
        "bytes_up_wire": sum(r["bytes_up_wire"] for r in rows),
        "bytes_down_wire": sum(r["bytes_down_wire"] for r in rows),
        "bytes_up_raw": sum(r["bytes_up_raw"] for r in rows),
        "bytes_down_raw": sum(r["bytes_down_raw"] for r in rows),
        "wall_s": round(wall_s, 3),
        **_stopped_early(out),
    }


def _stopped_early(out: Path) -> dict[str, Any]:
    """Why the server ended the run before fl.rounds (its privacy budget), if it did."""
    try:
        why = json.loads(StateLayout(out / "server").stopped_early.read_text())["reason"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return {"stopped_early": str(why)}


def export_final(exp: ExperimentConfig, out: Path) -> Path | None:
    """Write the final global policy as a lerobot pretrained directory."""
    if not isinstance(exp.backend, LerobotBackendConfig):
        return None
    from dvla.client.export import export_pretrained
    from dvla.common.safetensors_flat import read_arrays

    ckpts = StateLayout(out / "server").checkpoint_dirs()
    if not ckpts:
        return None
    values = read_arrays(ckpts[-1][1] / MASTER_FILE)
    return export_pretrained(
        exp, values, out / "final_policy", run_stats=StateLayout(out / "server").stats
    )


def run_experiment(
    config_path: Path,
    out: Path | None,
    resume: bool,
    dry_run: bool,
    listen: str = "127.0.0.1:0",
    export: bool = True,
    tls_dir: str | None = None,
) -> int:
    exp = load_config(config_path)
    out = out or Path("runs") / exp.name
    if dry_run and exp.eval.only:
        from dvla.experiment.evalonly import describe

        print(describe(exp))
        return exitcodes.OK
    if dry_run:
        print(format_plan(make_plan(exp, dataset_optional=True)))
        return exitcodes.OK
    runtime = require_runtime(exp.fl.execution)  # before the run dir: refused, nothing written
    prepare_run_dir(exp, config_path, out, resume)
    if exp.eval.only:
        from dvla.experiment.evalonly import evaluate_only

        return evaluate_only(exp, out)
    # From here the terminal shows the plan, the rounds and dvla's warnings; what the
    # libraries log in this process (the export loads lerobot and peft) goes to the file.
    configure_logging("info", log_file=tool_log(out))
    part = _load_or_make_partition(exp, out)
    plan = make_plan(exp, part, with_payload=False)
    print(format_plan(plan), flush=True)
    if tls_dir and runtime.sites_local:
        raise RunError(
            "--tls-dir is for execution grpc (remote sites); local sites talk "
            "to the server over loopback"
        )
    exp = pin_run(exp, out)  # a grpc run's scope, pinned before its server starts
    launcher = Launcher(exp, out, plan, listen, tls_dir)
    progress = Progress(exp, out)
    t0 = time.monotonic()

    def on_term(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM stops the run like Ctrl-C: daemons first

    signal.signal(signal.SIGTERM, on_term)
    try:
        if runtime.launch is not None:
            server = launcher.start_runtime()
            mode = exp.fl.runtime_mode or runtime.modes[0]
            progress.note(f"{exp.fl.execution} {mode}: pid {server.pid}, logs in {out}/logs")
        else:
            server = launcher.start_server(out / "config.yaml")
            progress.note(
                f"server on {server.ready['grpc_address']} "
                f"(metrics {server.ready['metrics_address']})"
            )
        if runtime.launch is not None:
            pass  # its one process runs the server and the sites
        elif not runtime.sites_local:
            port = server.ready["grpc_address"].rsplit(":", 1)[1]
            progress.note(
                f"waiting for {exp.num_clients} site(s): run on each site\n  "
                f"dvla-client --server HOST:{port} --site-id site-K "
                "--state-dir DIR --data DATASET"
            )
        else:
            for sid in plan.site_ids:
                launcher.start_site(sid)
        code, why = launcher.watch(progress)
    except KeyboardInterrupt:
        progress.note(
            f"interrupted: stopping; carry on with `decent-vla run {config_path} "
            f"--out {out} --resume`"
        )
        launcher.stop_all()
        return exitcodes.INTERRUPTED
    except (RuntimeError, TimeoutError) as err:
        gone = first_failed(launcher.children.children)  # before the stop: on its own
        launcher.stop_all()
        if gone is not None:
            why = f"{gone.describe()} (logs in {out / 'logs'})"
            raise RunFailed(child_code(gone.returncode), why) from None
        raise RunError(f"{err}\n{launcher.server.tail() if launcher.server else ''}") from None
    rc = server.wait()
    summary = _summary(exp, out, rc, time.monotonic() - t0)
    if "stopped_early" in summary:
        progress.note(
            f"stopped after round {summary['rounds_completed']} of {exp.fl.rounds}: "
            f"{summary['stopped_early']}"
        )
    if code == exitcodes.OK and export:
        from dvla.client.export import ExportError

        try:
            path = export_final(exp, out)
        except ExportError as err:  # the rounds are done and checkpointed: said, not fatal
            path = None
            summary["final_policy_refused"] = str(err)
            progress.note(f"final global policy not exported: {err}")
        if path is not None:
            summary["final_policy"] = str(path)
            progress.note(f"final global policy: {path} (lerobot from_pretrained loads it)")
    try:
        write_json_atomic(out / "summary.json", summary)
    except OSError as err:  # never masks the children's code; a full disk is still 6
        full = disk_full(err)
        if full is None:
            raise
        code = exit_after_cleanup(code, full)
        why = why or f"summary.json: {disk_full_message(full, out)}"
    if code != exitcodes.OK:  # one line: the child that ended the run, in its own words
        if progress.tty:  # run_command prints it where the status line was
            progress.stream.write("\r\x1b[2K")
        raise RunFailed(code, f"{why} (run directory {out}; logs in {out / 'logs'})")
    progress.note(f"run directory: {out}  (decent-vla report {out}; logs in {out / 'logs'})")
    return exitcodes.OK


def run_command(
    config: str,
    out: str | None,
    resume: bool,
    dry_run: bool,
    listen: str,
    tls_dir: str | None = None,
) -> int:
    try:
        return run_experiment(
            Path(config), Path(out) if out else None, resume, dry_run, listen, tls_dir=tls_dir
        )
    except RunFailed as err:  # a child's failure: its code (experiment/outcome.py)
        print(f"decent-vla run: {err}", file=sys.stderr)
        return err.code
    except (ConfigError, RunError, ValueError) as err:
        print(f"decent-vla run: {err}", file=sys.stderr)
        return exitcodes.USAGE if isinstance(err, ConfigError) else exitcodes.FAILURE
