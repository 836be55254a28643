"""Start real dvla-server / dvla-client processes on loopback for tests.

Every process gets BLAS threads pinned to 1, writes its log to a file, and is found
through its ready file (port 0, read back), never by a guessed port or a sleep.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dvla.common.readyfile import wait_ready_file

BIN = Path(sys.executable).parent


def make_certs(out: Path, *sites: str) -> Path:
    """deploy/make-certs.sh's CA, server and site certificates in ``out`` (skips the test
    where openssl is missing)."""
    import pytest

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (deploy/make-certs.sh needs it)")
    script = Path(__file__).resolve().parents[1] / "deploy" / "make-certs.sh"
    subprocess.run(
        ["bash", str(script), str(out), *sites], check=True, capture_output=True, timeout=120
    )
    return out


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        OMP_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        HF_HUB_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        PYTHONUNBUFFERED="1",
    )
    return env


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    ready: dict[str, Any] = field(default_factory=dict)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float) -> int:
        return self.popen.wait(timeout=timeout)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.alive():
            self.popen.send_signal(sig)
            self.popen.wait(timeout=30)

    def tail(self, n: int = 40) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return f"--- {self.name} (rc={self.popen.poll()}) ---\n" + "\n".join(lines[-n:])


def _spawn(
    name: str, argv: list[str], log: Path, env: dict[str, str] | None = None
) -> subprocess.Popen[bytes]:
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "ab")  # noqa: SIM115 (the child owns it)
    return subprocess.Popen(
        argv,
        stdout=f,
        stderr=subprocess.STDOUT,
        env=child_env() | (env or {}),
        stdin=subprocess.DEVNULL,
    )


def start_server(
    config: Path,
    state_dir: Path,
    work: Path,
    name: str = "server",
    timeout_s: float = 60,
    listen: str = "127.0.0.1:0",
    tls_dir: Path | None = None,
    env: dict[str, str] | None = None,
    extra: list[str] | None = None,
) -> Proc:
    ready = work / f"{name}.ready.json"
    ready.unlink(missing_ok=True)
    exe = shutil.which("dvla-server", path=str(BIN)) or "dvla-server"
    p = _spawn(
        name,
        [
            exe,
            "--config",
            str(config),
            "--listen",
            listen,
            "--metrics-listen",
            "127.0.0.1:0",
            "--state-dir",
            str(state_dir),
            "--ready-file",
            str(ready),
            *(["--tls-dir", str(tls_dir)] if tls_dir else ["--insecure"]),
            *(extra or []),
        ],
        work / f"{name}.log",
        env,
    )
    proc = Proc(name, p, work / f"{name}.log")
    proc.ready = wait_ready_file(ready, timeout_s, alive=proc.alive)
    return proc


def start_client(
    server: str,
    site_id: str,
    state_dir: Path,
    work: Path,
    extra: list[str] | None = None,
    timeout_s: float = 120,
    env: dict[str, str] | None = None,
) -> Proc:
    ready = work / f"{site_id}.ready.json"
    ready.unlink(missing_ok=True)
    exe = shutil.which("dvla-client", path=str(BIN)) or "dvla-client"
    argv = [
        exe,
        "--server",
        server,
        "--site-id",
        site_id,
        "--state-dir",
        str(state_dir),
        "--ready-file",
        str(ready),
        "--retry-budget-s",
        "120",
        *(extra or []),
    ]
    if "--tls-dir" not in argv:
        argv.append("--insecure")
    p = _spawn(site_id, argv, work / f"{site_id}.log", env)
    proc = Proc(site_id, p, work / f"{site_id}.log")
    proc.ready = wait_ready_file(ready, timeout_s, alive=proc.alive)
    return proc


def decent_vla(*args: str, timeout_s: float = 600) -> subprocess.CompletedProcess[str]:
    """`decent-vla ARGS...` in a child with the test environment, output captured."""
    return subprocess.run(
        [str(BIN / "decent-vla"), *args],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
    )


def scrape(address: str) -> dict[str, float]:
    """Prometheus text from a daemon, as {'name{labels}': value}."""
    import urllib.request

    with urllib.request.urlopen(f"http://{address}/metrics", timeout=10) as r:
        text = r.read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            out[key] = float(value)
    return out


def run_tiny_federation(
    pretrained: Path,
    dataset: Path,
    tmp: Path,
    policy: str,
    scope: str = "full",
    extra: dict[str, Any] | None = None,
    rounds: int = 2,
    local_steps: int = 2,
    fl: dict[str, Any] | None = None,
    out_name: str = "run",
) -> Path:
    """`decent-vla run` of a tiny lerobot policy at 2 sites (2 rounds of 2 steps unless
    told otherwise; ``fl`` adds to the fl section); the run directory."""

    backend = {
        "name": "lerobot",
        "policy": policy,
        "pretrained": str(pretrained),
        "scope": scope,
        "device": "cpu",
        "batch_size": 2,
        **(extra or {}),
    }
    cfg = {
        "name": f"{policy}-{scope}",
        "backend": backend,
        "data": {"repo_id": str(dataset), "partitioning": {"num_clients": 2, "val_fraction": 0.25}},
        "fl": {"rounds": rounds, "local_steps": local_steps, **(fl or {})},
        "transfer": {"chunk_size_bytes": 65536},
        "server": {"done_grace_s": 10},
    }
    return run_config(cfg, tmp, out_name)


def run_config(cfg: dict[str, Any], tmp: Path, out_name: str = "run") -> Path:
    """`decent-vla run` of the experiment ``cfg`` in ``tmp``, asserted to exit 0 (the
    daemons' log tails in the message otherwise); the run directory."""
    import yaml

    config = tmp / f"{out_name}.yaml"
    config.write_text(yaml.safe_dump(cfg))
    out = tmp / out_name
    r = subprocess.run(
        [str(BIN / "decent-vla"), "run", str(config), "--out", str(out)],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=600,
    )
    logs = "\n".join(p.read_text()[-2000:] for p in (out / "logs").glob("*.log"))
    assert r.returncode == 0, r.stderr[-3000:] + logs
    return out
