"""Flower 1.42's deployment runtime on loopback, for bench/peer_flower.py: its venv
(.dvla/flower-peer, made on first use), a SuperLink and SITES SuperNodes on free ports in
a temporary FLWR_HOME, one `flwr run` of the transport-only app in bench/flower_peer, and
the peak RSS of every process the runtime starts.

In 1.42 the Fleet, Control and Runtime APIs are HTTP on the SuperLink's one --port (its
gRPC servers start only behind FLWR_INTERNAL_GRPC_*). The SuperNodes dial the SuperLink
through bench/link.py's relay with no rate and no delay, whose byte counts are Flower's
wire bytes; the ServerApp's own Runtime API traffic to the SuperLink stays on the server
host and is not counted.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import psutil
from link import LinkEmulator
from transport import STEADY_ROUND, _mean, _status_kib

from dvla.common.supervisor import ChildExited, Supervisor

FLWR_VERSION = "1.42.0"
BENCH = Path(__file__).resolve().parent
VENV = BENCH.parent / ".dvla" / "flower-peer"
APP = BENCH / "flower_peer"
SITES = 2
RUN_TIMEOUT_S = 3600


def say(line: str) -> None:
    print(line, flush=True)


def flower_venv() -> Path:
    """The bin dir of .dvla/flower-peer, with flwr==FLWR_VERSION installed in it."""
    py = VENV / "bin" / "python"
    probe = "import importlib.metadata as m; print(m.version('flwr'))"
    if py.exists():
        got = subprocess.run([py, "-c", probe], capture_output=True, text=True)
        if got.returncode == 0 and got.stdout.strip() == FLWR_VERSION:
            return py.parent
    root = (
        os.environ.get("PYENV_ROOT")
        or subprocess.run(
            ["pyenv", "root"], capture_output=True, text=True, check=True
        ).stdout.strip()
    )
    base = Path(root) / "versions" / "3.12.1" / "bin" / "python"
    if not base.exists():
        raise RuntimeError(f"no Python 3.12.1 at {base}: install it with `pyenv install 3.12.1`")
    say(f"creating {VENV} (flwr=={FLWR_VERSION})")
    subprocess.run([base, "-m", "venv", VENV], check=True)
    subprocess.run([py, "-m", "pip", "install", "-q", f"flwr=={FLWR_VERSION}"], check=True)
    return py.parent


def free_ports(n: int) -> list[int]:
    """n distinct ports the kernel had free (all bound at once, then released)."""
    socks = [socket.create_server(("127.0.0.1", 0)) for _ in range(n)]
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def tail(path: Path, lines: int = 15) -> str:
    text = path.read_text(errors="replace").splitlines() if path.exists() else []
    return f"--- {path.name} ---\n" + "\n".join(text[-lines:])


class TreeWatch:
    """Memory of process trees, sampled every 0.2 s: each process's peak (VmHWM, exact)
    and, per tree and over all, the largest sum of the resident sets at one sample
    (RssAnon + RssFile; a sum of the peaks would add peaks that never coincide)."""

    def __init__(self, roots: dict[str, int], with_roots: bool = True) -> None:
        self.roots, self.with_roots = roots, with_roots
        self.peak: dict[int, tuple[str, str, int]] = {}  # pid -> (tree, name, KiB)
        self.side = dict.fromkeys(roots, 0)
        self.all = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name="tree-watch")
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            total = 0
            for tree, pid in self.roots.items():
                now = 0
                for p in _tree(pid)[0 if self.with_roots else 1 :]:
                    st = _status_kib(p.pid)  # {} once gone, 0s once a zombie
                    _, name, top = self.peak.get(p.pid, ("", _name(p), 0))
                    self.peak[p.pid] = (tree, name, max(top, st.get("VmHWM", 0)))
                    now += st.get("RssAnon", 0) + st.get("RssFile", 0)
                self.side[tree] = max(self.side[tree], now)
                total += now
            self.all = max(self.all, total)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()

    def largest(self, prefix: str) -> tuple[str, int]:
        """The largest process of the trees named ``prefix*``: its name and peak KiB."""
        got = [(kib, name) for tree, name, kib in self.peak.values() if tree.startswith(prefix)]
        kib, name = max(got, default=(0, "-"))
        return name, kib


def _tree(pid: int) -> list[psutil.Process]:
    try:
        root = psutil.Process(pid)
        return [root, *root.children(recursive=True)]
    except psutil.Error:
        return []


def _name(p: psutil.Process) -> str:
    """A Flower process's command name (console scripts run as `python .../flwr-...`)."""
    try:
        args = [Path(a).name for a in p.cmdline()]
    except psutil.Error:
        return "?"
    return next((a for a in args if a.startswith(("flower-", "flwr-"))), args[0] if args else "?")


def _wait_port(port: int, procs: Supervisor, timeout_s: float) -> None:
    log = procs["superlink"].log_path
    try:  # uvicorn binds once the app is built
        procs.wait_port(port, timeout_s)
    except ChildExited as err:
        code = err.child.returncode
        raise RuntimeError(f"flower-superlink exited ({code})\n{tail(log)}") from None
    except TimeoutError:
        msg = f"flower-superlink not listening on {port} in {timeout_s} s\n{tail(log)}"
        raise RuntimeError(msg) from None


class FlowerRuntime:
    """A SuperLink and SITES SuperNodes in a temporary FLWR_HOME, stopped on exit.

    ``relay``: each SuperNode reaches the SuperLink through a relay of its own
    (bench/link.py) that counts the bytes; ``link`` (rate in bit/s, one-way delay in s)
    makes each relay a link of that rate and delay."""

    def __init__(
        self, bin_dir: Path, home: Path, relay: bool, link: tuple[float, float] | None = None
    ) -> None:
        self.bin, self.home, self.use_relay, self.link = bin_dir, home, relay or bool(link), link
        self.env = dict(
            os.environ,
            PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
            FLWR_HOME=str(home),
            FLWR_TELEMETRY_ENABLED="0",
            FLWR_DISABLE_UPDATE_CHECK="1",
            OMP_NUM_THREADS="1",  # as transport.py gives dvla's daemons
            PYTHONUNBUFFERED="1",
        )
        self.env.pop("VIRTUAL_ENV", None)
        # In our own session, stopped by PID with their trees (Flower starts its SuperExec
        # and app processes in sessions of their own); SIGKILL after 10 s.
        self.procs = Supervisor(home, append=False, grace_s=10)
        self.relays: list[LinkEmulator] = []
        self.watch: TreeWatch | None = None

    def _spawn(self, name: str, *args: str) -> None:
        argv = [str(self.bin / args[0]), *args[1:]]
        self.procs.spawn(name, argv, env=self.env, cwd=self.home, session=False)

    def __enter__(self) -> FlowerRuntime:
        link_port, *node_ports = free_ports(1 + SITES)
        try:
            self._spawn("superlink", "flower-superlink", "--insecure", "--host", "127.0.0.1",
                        "--port", str(link_port),
                        "--disable-runtime-dependency-installation")  # fmt: skip
            _wait_port(link_port, self.procs, 120)
            fleet = f"127.0.0.1:{link_port}"
            rate, delay = self.link or (float("inf"), 0.0)
            for i, port in enumerate(node_ports):
                dial = fleet
                if self.use_relay:
                    self.relays.append(LinkEmulator(fleet, rate_bps=rate, delay_s=delay).start())
                    dial = self.relays[-1].address
                self._spawn(f"site-{i}", "flower-supernode", "--insecure", "--superlink", dial,
                            "--port", str(port), "--node-config", f"partition-id={i}")  # fmt: skip
            self.watch = TreeWatch({c.name: c.pid for c in self.procs.children})
            (self.home / "config.toml").write_text(
                f'[superlink]\ndefault = "bench"\n\n[superlink.bench]\n'
                f'address = "127.0.0.1:{link_port}"\ninsecure = true\n'
            )
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_: object) -> None:
        # SuperNodes first: a SuperNode that outlives its SuperLink redials it.
        names = [c.name for c in self.procs.children]
        self.procs.stop([n for n in names if n != "superlink"], at_once=True)
        for relay in self.relays:
            relay.stop()
        self.procs.stop([n for n in names if n == "superlink"])
        if self.watch is not None:
            self.watch.stop()

    def check_alive(self) -> None:
        gone = self.procs.exited()
        if gone is not None:
            raise RuntimeError(f"{gone.name} exited ({gone.returncode})\n{self.tails()}")

    def tails(self) -> str:
        return "\n".join(tail(p) for p in sorted(self.home.glob("*.log")))

    def wire_bytes(self) -> int:
        return sum(sum(relay.moved()) for relay in self.relays)


def flower_case(
    bin_dir: Path, params: int, rounds: int, relay: bool, link: tuple[float, float] | None = None
) -> dict[str, Any]:
    """One Flower run; ``link``: each SuperNode behind a link of (rate bit/s, one-way delay s)."""
    with (
        tempfile.TemporaryDirectory(prefix="dvla-flower-") as d,
        FlowerRuntime(bin_dir, Path(d), relay, link) as rt,
    ):
        figures = _flower_run(rt, params, rounds)
    assert rt.watch is not None
    w = rt.watch
    server_name, server_kib = w.largest("superlink")
    site_name, site_kib = w.largest("site-")
    return {
        **figures,
        "server_mb": w.side["superlink"] / 1024,
        "site_mb": max(w.side[f"site-{i}"] for i in range(SITES)) / 1024,
        "all_mb": w.all / 1024,
        "server_largest": f"{server_name} {server_kib / 1024:.0f}",
        "site_largest": f"{site_name} {site_kib / 1024:.0f}",
    }


def _flower_run(rt: FlowerRuntime, params: int, rounds: int) -> dict[str, float]:
    """One `flwr run` of the app; per-round times from the ServerApp's stamps, wire bytes
    from the relay's counts read at each stamp."""
    timing = rt.home / "timing.jsonl"
    cmd = [str(rt.bin / "flwr"), "run", str(APP), "bench", "--stream",
           "-c", f"num-params={params}", "-c", f"num-rounds={rounds}",
           "-c", f'timing-file="{timing}"']  # fmt: skip
    t0 = time.time()
    run = Supervisor(rt.home, append=False, grace_s=5)
    cli = run.spawn("flwr-run", cmd, env=rt.env, cwd=rt.home, session=False)
    stamps: dict[int, float] = {}
    wire: dict[int, int] = {}
    seen = 0
    with run:
        while True:
            lines = timing.read_text().split("\n")[:-1] if timing.exists() else []
            for e in map(json.loads, lines[seen:]):
                if e["event"] == "round":
                    r = e["round"]
                    stamps[r], wire[r] = e["t"], rt.wire_bytes()
                    if r == 0:
                        say(f"  flower {params / 1e6:.0f}M: rounds start {e['t'] - t0:.1f} s "
                            "after `flwr run`")  # fmt: skip
                    else:
                        say(f"  flower {params / 1e6:.0f}M round {r}/{rounds}: "
                            f"{stamps[r] - stamps[r - 1]:.1f} s, "
                            f"wire {(wire[r] - wire[r - 1]) / 1e6:.0f} MB")  # fmt: skip
            seen = len(lines)
            last = json.loads(lines[-1]) if lines else {}
            if last.get("event") == "done":
                done = last["t"]
                break
            rt.check_alive()
            if cli.returncode not in (None, 0):
                raise RuntimeError(f"flwr run exited ({cli.returncode})\n{rt.tails()}")
            if time.time() - t0 > RUN_TIMEOUT_S:
                raise RuntimeError(f"Flower run not done in {RUN_TIMEOUT_S} s\n{rt.tails()}")
            time.sleep(0.5)  # polling the ServerApp's stamp file
    every = {r: stamps[r] - stamps[r - 1] for r in range(1, rounds + 1)}
    return {
        "round_all_s": _mean(every.values()),
        "round_s": _mean(c for r, c in every.items() if r >= min(STEADY_ROUND, rounds)),
        "wall_s": done - t0,
        "wire_mb_round": (wire[rounds] - wire[0]) / rounds / 1e6 if rt.relays else float("nan"),
    }
