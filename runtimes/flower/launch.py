"""``decent-vla run`` under ``fl.execution: flower``: Flower carries the rounds.

``fl.runtime_mode: simulation`` runs our ServerApp and ClientApp in Flower's simulation
runtime (``flwr.simulation.run_simulation``, Ray), one virtual SuperNode per site.
``deployment`` runs Flower's deployment runtime on loopback: one ``flower-superlink`` and
one ``flower-supernode`` per site (127.0.0.1, free ports, in the run's own ``FLWR_HOME``),
then ``flwr run`` of the app; everything it started is stopped by PID. The links are
plaintext (``--insecure``) unless ``--tls-dir DIR`` names certificates in the layout of
deploy/make-certs.sh (``DIR/server/{ca.crt,server.crt,server.key}``): then the SuperLink
serves TLS and the SuperNodes and ``flwr run`` verify it against ``ca.crt``, as sites on
other machines do (docs/howto/flower-and-nvflare.md).

A SuperNode that exits does not end the run: the federation carries on by its quorum
(``fl.min_sites``) or fails, naming the site, when too few are left (exit code 5).

Either way this module runs as the run's one child process (``python -m
dvla.runtimes.flower.launch``), so ``decent-vla run`` watches it like ``dvla-server``:
``RUN/server`` holds the checkpoints and ``rounds.jsonl``, ``RUN/sites/SITE`` each site's
state, ``RUN/logs`` the logs.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from dvla.common import exitcodes
from dvla.common.config import load_config
from dvla.common.diskfull import disk_full, disk_full_message
from dvla.common.logs import configure_logging
from dvla.common.state_layout import StateLayout
from dvla.common.supervisor import ChildExited, Supervisor
from dvla.runtimes import verdict
from dvla.runtimes.flower.server_app import OUTCOME_FILE

log = structlog.get_logger("dvla.run")
CONNECTION = "dvla"
APP_TOML = """\
# The decent-vla Flower app: our ServerApp and ClientApp, from the installed package.
[project]
name = "decent-vla-flower"
version = "1.0.0"
description = "decent-vla federation carried by Flower"
license = "Apache-2.0"
dependencies = []

[tool.flwr.app]
publisher = "decent-vla"

[tool.flwr.app.components]
serverapp = "dvla.runtimes.flower.server_app:app"
clientapp = "dvla.runtimes.flower.client_app:app"

[tool.flwr.app.config]
experiment = ""
state-dir = ""
partition = ""
bootstrap-site = ""
num-sites = 0
"""


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def server_settings(out: Path, bootstrap: str | None) -> dict[str, str]:
    part = out / "partition.json"
    return {
        "experiment": str(out / "config.yaml"),
        "state-dir": str(out / "server"),
        "partition": str(part) if part.exists() else "",
        "bootstrap-site": bootstrap or "",
    }


def simulate(out: Path, sites: list[str], bootstrap: str | None) -> int:
    from flwr.simulation import run_simulation

    from dvla.runtimes.flower.client_app import make_client_app
    from dvla.runtimes.flower.server_app import make_server_app

    # One worker per site at most: Flower hands a site's task to any free worker, and
    # each worker that ran a site holds its backend (a policy, on the device), so more
    # workers than sites only multiply memory and state reloads.
    cpus = max(1, min(os.cpu_count() or 1, len(sites)))
    run_simulation(
        make_server_app(server_settings(out, bootstrap)),
        make_client_app({"sites-dir": str(out / "sites")}),
        num_supernodes=len(sites),
        backend_config={
            "client_resources": {"num_cpus": 1, "num_gpus": 0},
            "init_args": {"num_cpus": cpus, "include_dashboard": False},
        },
    )
    return _outcome(out)


def _outcome(out: Path) -> int:
    """The federation's own verdict: its last checkpoint is the experiment's last round;
    short of it, the ServerApp's record says whether it failed (too few sites left). A
    full disk is exit 6 either way: met only by the final metrics file, it still is."""
    exp = load_config(out / "config.yaml")
    code = failure(verdict.read(out / "server" / OUTCOME_FILE))[0]
    if code == exitcodes.CHECKPOINT_FAILED:
        return code
    if StateLayout(out / "server").checkpoint(exp.fl.rounds).is_dir():
        return exitcodes.OK
    return code


def failure(record: dict[str, Any] | None) -> tuple[int, str | None]:
    """The exit code of a federation short of its last round, by the ServerApp's record
    (None: it recorded nothing), and the one line that says why (None: interrupted)."""
    record = record or {}
    if record.get("disk_full"):  # its state directory is full: not restarted (exit 6)
        return exitcodes.CHECKPOINT_FAILED, f"the federation stopped: {record['disk_full']}"
    if record.get("failed"):  # too few sites left
        return exitcodes.UNREACHABLE, f"the federation cannot go on: {record['failed']}"
    return exitcodes.INTERRUPTED, None


def _free_port() -> int:
    with socket.create_server(("127.0.0.1", 0)) as s:
        port: int = s.getsockname()[1]
        return port


class _Deployment:
    """A SuperLink and a SuperNode per site on loopback, in ``home``; stopped on exit.
    With ``tls`` (a make-certs.sh ``server`` folder) the SuperLink serves TLS."""

    def __init__(
        self, out: Path, sites: list[str], data: str | None, tls: Path | None = None
    ) -> None:
        self.out, self.sites, self.data = out, sites, data
        self.tls = tls.resolve() if tls is not None else None
        if self.tls is not None:
            missing = [
                n for n in ("ca.crt", "server.crt", "server.key") if not (self.tls / n).is_file()
            ]
            if missing:
                raise ValueError(
                    f"--tls-dir {self.tls} lacks {', '.join(missing)}; it must hold ca.crt, "
                    "server.crt and server.key (deploy/make-certs.sh OUT site-0 ... writes "
                    "them to OUT/server)"
                )
        self.home = out / "flower"
        self.home.mkdir(parents=True, exist_ok=True)
        self.bin = Path(sys.executable).parent
        self.env = dict(
            os.environ,
            # The SuperLink and SuperNodes start Flower's own processes from PATH.
            PATH=f"{self.bin}{os.pathsep}{os.environ.get('PATH', '')}",
            FLWR_HOME=str(self.home),
            FLWR_TELEMETRY_ENABLED="0",
            FLWR_DISABLE_UPDATE_CHECK="1",
            PYTHONUNBUFFERED="1",
        )
        # Each in a session of its own, stopped with its tree and session by PID (Flower's
        # own app processes too), SuperNodes before the SuperLink they would redial.
        self.procs = Supervisor(out / "logs", prefix="flower-", label="Flower", events="flower")
        self.port = 0

    def _spawn(self, name: str, *argv: str) -> None:
        self.procs.spawn(name, [str(self.bin / argv[0]), *argv[1:]], env=self.env, cwd=self.home)

    def _wait_listening(self, timeout_s: float) -> None:
        try:  # the SuperLink binds once its HTTP app is built
            self.procs.wait_port(self.port, timeout_s)
        except ChildExited as err:
            code = err.child.returncode
            raise RuntimeError(f"flower-superlink exited with code {code}") from None
        except TimeoutError:
            msg = f"flower-superlink did not listen on {self.port} in {timeout_s} s"
            raise RuntimeError(msg) from None

    def _link_security(self) -> list[str]:
        if self.tls is None:
            return ["--insecure"]
        return [
            "--ssl-ca-certfile",
            str(self.tls / "ca.crt"),
            "--ssl-certfile",
            str(self.tls / "server.crt"),
            "--ssl-keyfile",
            str(self.tls / "server.key"),
        ]

    def _node_security(self) -> list[str]:
        return (
            ["--insecure"]
            if self.tls is None
            else ["--root-certificates", str(self.tls / "ca.crt")]
        )

    def _cli_security(self) -> str:
        if self.tls is None:
            return "insecure = true\n"
        return f"root-certificates = {_toml_str(str(self.tls / 'ca.crt'))}\n"

    def __enter__(self) -> _Deployment:
        self.port = _free_port()
        try:
            self._spawn(
                "superlink",
                "flower-superlink",
                *self._link_security(),
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--disable-runtime-dependency-installation",
            )
            self._wait_listening(120)
            for sid in self.sites:
                cfg = (
                    f"site-id={_toml_str(sid)} state-dir={_toml_str(str(self.out / 'sites' / sid))}"
                )
                if self.data:
                    cfg += f" data={_toml_str(self.data)}"
                self._spawn(
                    sid,
                    "flower-supernode",
                    *self._node_security(),
                    "--superlink",
                    f"127.0.0.1:{self.port}",
                    "--port",
                    str(_free_port()),
                    "--node-config",
                    cfg,
                )
            (self.home / "config.toml").write_text(
                f'[superlink]\ndefault = "{CONNECTION}"\n\n[superlink.{CONNECTION}]\n'
                f'address = "127.0.0.1:{self.port}"\n' + self._cli_security()
            )
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_: object) -> None:
        self.procs.stop()


def _watch(dep: _Deployment, out: Path, alive: Callable[[], bool]) -> None:
    """Until the run's CLI ends or the federation has its verdict. The SuperLink's exit
    ends the run; a SuperNode's does not: the federation goes on by quorum without it
    (the ServerApp counts the site out when Flower reports its node gone)."""
    gone: set[str] = set()
    while alive():
        link = dep.procs["superlink"]
        if not link.alive():
            raise ChildExited(link, "Flower")
        for child in dep.procs.children:
            if child is not link and not child.alive() and child.name not in gone:
                gone.add(child.name)
                log.warning("flower.site_exited", site=child.name, code=child.returncode)
        if _outcome(out) != exitcodes.INTERRUPTED:
            return
        time.sleep(0.5)  # `flwr run --stream` ends with the run: watch it


def deploy(
    out: Path, sites: list[str], bootstrap: str | None, data: str | None, tls: Path | None = None
) -> int:
    app = out / "flower" / "app"
    app.mkdir(parents=True, exist_ok=True)
    (app / "pyproject.toml").write_text(APP_TOML)
    settings = {**server_settings(out, bootstrap), "num-sites": str(len(sites))}
    with _Deployment(out, sites, data, tls) as dep:
        argv = [str(dep.bin / "flwr"), "run", str(app), CONNECTION, "--stream"]
        for k, v in settings.items():
            argv += ["--run-config", f"{k}={v if k == 'num-sites' else _toml_str(v)}"]
        # The CLI shares our session; stopped (if still running) before the deployment.
        with Supervisor(out / "logs", prefix="flower-") as run:
            cli = run.spawn("run", argv, env=dep.env, cwd=dep.home, session=False)
            log.info("flower.run", pid=cli.pid, app=str(app), tls=tls is not None)
            _watch(dep, out, cli.alive)
            # The verdict is on disk: the run is over for us (the CLI is stopped if it
            # lingers).
            with contextlib.suppress(subprocess.TimeoutExpired):
                cli.wait(timeout=120)
    return _outcome(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dvla.runtimes.flower.launch")
    p.add_argument("mode", choices=["simulation", "deployment"])
    p.add_argument("--out", required=True, help="the run directory (decent-vla run --out)")
    p.add_argument("--site", action="append", required=True, help="a site id (repeat)")
    p.add_argument("--bootstrap-site", default=None)
    p.add_argument("--data", default=None)
    p.add_argument(
        "--tls-dir",
        type=Path,
        default=None,
        help="deployment: TLS between SuperLink and SuperNodes; the folder holds ca.crt, "
        "server.crt and server.key (deploy/make-certs.sh writes them to OUT/server)",
    )
    a = p.parse_args(argv)
    configure_logging("info", json_logs=True)
    out = Path(a.out)
    if a.tls_dir is not None and a.mode != "deployment":
        p.error("--tls-dir is for deployment mode (the simulation runtime has no links)")

    def on_term(signum: int, _frame: object) -> None:
        # `decent-vla run` stops us with SIGTERM; the SuperLink and SuperNodes sit in
        # sessions of their own, so they go only if the blocks that stop them run.
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        # This run's verdict only, its space kept for a full disk (runtimes/verdict.py).
        verdict.reserve(out / "server" / OUTCOME_FILE)
        if a.mode == "simulation":
            rc = simulate(out, a.site, a.bootstrap_site)
        else:
            rc = deploy(out, a.site, a.bootstrap_site, a.data, a.tls_dir)
    except KeyboardInterrupt:
        print("flower: interrupted; Flower's processes were stopped", file=sys.stderr)
        return exitcodes.INTERRUPTED
    except (RuntimeError, OSError, ValueError) as err:
        full = disk_full(err)
        if full is not None:
            print(f"flower: {disk_full_message(full, out / 'server')}", file=sys.stderr)
            return exitcodes.CHECKPOINT_FAILED
        print(f"flower: {err}", file=sys.stderr)
        return exitcodes.FAILURE
    line = failure(verdict.read(out / "server" / OUTCOME_FILE))[1] if rc != exitcodes.OK else None
    if line is not None:
        log.error("flower.federation_failed", code=rc, reason=line)
        print(f"flower: {line}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
