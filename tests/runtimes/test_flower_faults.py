"""Faults under Flower, each a real `decent-vla run` (or the launch it starts): a signal
stops the run with exit 3 and its whole process tree, and `--resume` ends on the master an
uninterrupted run ends on; a SuperNode killed mid-round leaves the round to the quorum, or
fails the run naming the site (exit 5), in bounded time; the deployment runs over TLS.

In `make test-runtimes` (marker runtimes_slow), not `make test`: each run starts Ray or a
SuperLink and SuperNodes, 30-90 s apiece on 2 cores.
"""

from __future__ import annotations

import signal
import socket
import ssl
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.procs import child_env, make_certs
from tests.runtimes.equivalence import master
from tests.runtimes.faults import Run, experiment, signal_then_resume, site_killed_mid_round

pytest.importorskip("flwr", reason="Flower is the .[flower] extra (make install has it)")
pytestmark = [pytest.mark.loopback, pytest.mark.runtimes_slow]
FEDAVG = {"name": "fedavg"}


@pytest.mark.parametrize(
    ("mode", "sig"),
    [("simulation", signal.SIGINT), ("deployment", signal.SIGTERM)],
    ids=["simulation-sigint", "deployment-sigterm"],
)
def test_a_signal_stops_the_run_and_resume_ends_bit_identical(
    tmp_path: Path,
    mode: str,
    sig: int,
    runs: list[Run],
    local_run: Callable[[dict[str, Any]], Path],
) -> None:
    signal_then_resume(tmp_path, "flower", mode, sig, runs, local_run)


@pytest.mark.parametrize(
    ("min_sites", "want"), [(1, 0), (None, 5)], ids=["quorum-completes", "quorum-lost-fails"]
)
def test_a_supernode_killed_mid_round(
    tmp_path: Path, min_sites: int | None, want: int, runs: list[Run]
) -> None:
    """site-1's SuperNode and its ClientApp die while round 2 is out. Flower answers
    for the node only once it misses its heartbeats (about a minute); the round's window
    (fl.round_timeout_s, 20 s here) bounds the wait sooner."""
    launch_log = site_killed_mid_round(tmp_path, "flower", min_sites, want, runs, 240)
    assert '"flower.site_exited"' in launch_log and '"site-1"' in launch_log


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"), "site-0", "site-1")


def _tls_peer(port: int, ca: Path) -> dict[str, Any]:
    """The certificate the listener on ``port`` presents, verified against ``ca``."""
    ctx = ssl.create_default_context(cafile=str(ca))
    ctx.set_alpn_protocols(["h2"])
    with (
        socket.create_connection(("127.0.0.1", port), timeout=10) as raw,
        ctx.wrap_socket(raw, server_hostname="127.0.0.1") as tls,
    ):
        peer: dict[str, Any] = tls.getpeercert() or {}
        return peer


def test_deployment_over_tls_ends_on_the_local_master(
    tmp_path: Path, certs: Path, runs: list[Run], local_run: Callable[[dict[str, Any]], Path]
) -> None:
    """The launch with --tls-dir: the SuperLink serves TLS with the server certificate,
    the SuperNodes and `flwr run` verify it against ca.crt, and the rounds run as in the
    clear."""
    out = tmp_path / "run"
    out.mkdir()
    cfg = yaml.safe_load(experiment(tmp_path, "flower", "deployment").read_text())
    cfg["backend"]["step_time_s"] = 0.0
    (out / "config.yaml").write_text(yaml.safe_dump(cfg))
    (out / "logs").mkdir()
    argv = [sys.executable, "-m", "dvla.runtimes.flower.launch", "deployment", "--out", str(out)]
    argv += ["--site", "site-0", "--site", "site-1", "--tls-dir", str(certs / "server")]
    p = subprocess.Popen(
        argv,
        stdout=subprocess.DEVNULL,
        stderr=open(out / "logs" / "launch.stderr", "ab"),  # noqa: SIM115 (the child owns it)
        stdin=subprocess.DEVNULL,
        env=child_env(),
        start_new_session=True,
    )
    run = Run.adopt(p, out)
    runs.append(run)
    toml = out / "flower" / "config.toml"
    run.wait_until("flwr's connection config", toml.is_file, 180)
    assert "root-certificates" in toml.read_text() and "insecure" not in toml.read_text()
    port = int(toml.read_text().split('address = "127.0.0.1:')[1].split('"')[0])
    peer = _tls_peer(port, certs / "server" / "ca.crt")
    assert dict(x[0] for x in peer["subject"])["commonName"]
    with pytest.raises(ssl.SSLError):  # a CA of its own does not verify it
        _tls_peer(port, certs / "site-0" / "site.crt")
    assert run.finish(timeout_s=300) == 0, run.output()
    assert run.left() == []
    assert master(out) == master(local_run(FEDAVG))


def test_tls_dir_is_checked_before_anything_starts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "config.yaml").write_text(experiment(tmp_path, "flower", "deployment").read_text())
    argv = [sys.executable, "-m", "dvla.runtimes.flower.launch", "deployment", "--out", str(out)]
    argv += ["--site", "site-0", "--tls-dir", str(tmp_path)]
    r = subprocess.run(
        argv, capture_output=True, text=True, env=child_env(), timeout=120, stdin=subprocess.DEVNULL
    )
    assert r.returncode == 1
    assert f"--tls-dir {tmp_path} lacks ca.crt, server.crt, server.key" in r.stderr
    assert not (out / "logs" / "flower-superlink.log").exists()
