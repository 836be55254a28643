"""Real `decent-vla run`s under Flower and NVFlare, interrupted or with a site killed, and
the check that nothing they started is left running.

A run is started in a session of its own (so SIGINT to its process group is a Ctrl-C of
the whole command, and reaches no test process). While the test waits on it, every
process below it is recorded, Flower's and NVFlare's own included (some sit in sessions
of their own, some are re-parented when their parent exits): afterwards none of them may
be running. The `runs` fixture (conftest.py) kills whatever a failed test left.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import psutil
import yaml

from dvla.common.procs import stop_tree, tree
from tests.procs import BIN, child_env
from tests.runtimes.equivalence import CONFIG, tails


def experiment(tmp: Path, execution: str, mode: str, **fl: Any) -> Path:
    """configs/tests/numpy_2sites.yaml (FedAvg, 3 rounds) under ``execution``/``mode``,
    with local steps that take 1 s each (the same maths: the step time only waits), so a
    signal or a kill lands inside a round; ``fl`` and ``server=`` override keys."""
    cfg = yaml.safe_load(CONFIG.read_text())
    cfg["backend"]["step_time_s"] = 1.0
    cfg["fl"].update(execution=execution, runtime_mode=mode, strategy={"name": "fedavg"})
    server = fl.pop("server", None)
    cfg["fl"].update(fl)
    if server:
        cfg["server"] = server
    path = tmp / f"{execution}-{mode}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def running(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


class Run:
    """One `decent-vla run` child and every process seen below it."""

    def __init__(self, config: Path, out: Path, *args: str) -> None:
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self.stdout = out.parent / f"{out.name}.stdout"
        self.stderr = out.parent / f"{out.name}.stderr"
        argv = [str(BIN / "decent-vla"), "run", str(config), "--out", str(out), *args]
        with open(self.stdout, "ab") as o, open(self.stderr, "ab") as e:
            self.popen = subprocess.Popen(
                argv,
                stdout=o,
                stderr=e,
                stdin=subprocess.DEVNULL,
                env=child_env(),
                start_new_session=True,
            )
        self.seen: dict[int, psutil.Process] = {}

    @classmethod
    def adopt(cls, popen: subprocess.Popen[bytes], out: Path) -> Run:
        """A run of another command (a runtime's launch), started by the test."""
        run = cls.__new__(cls)
        run.out, run.popen, run.seen = out, popen, {}
        run.stdout = run.stderr = out / "logs" / "launch.stderr"
        return run

    def record(self) -> None:
        for p in tree(self.popen):
            self.seen.setdefault(p.pid, p)

    def wait_until(self, what: str, ready: Callable[[], bool], timeout_s: float) -> None:
        """Poll ``ready`` (recording the tree) until it holds; fails if the run exits first
        or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            self.record()
            assert self.popen.poll() is None, f"the run exited ({self.popen.returncode}) " + (
                f"before {what}\n{self.output()}"
            )
            assert time.monotonic() < deadline, f"no {what} in {timeout_s} s\n{self.output()}"
            time.sleep(0.2)  # files and processes of another program: nothing to wait on
        self.record()

    def checkpoint(self, number: int) -> Path:
        return self.out / "server" / "checkpoints" / f"round-{number:06d}"

    def wait_round(self, number: int, timeout_s: float = 300) -> None:
        ckpt = self.checkpoint(number)
        self.wait_until(f"round {number}'s checkpoint", ckpt.is_dir, timeout_s)

    def interrupt(self, sig: int) -> None:
        """SIGINT as a terminal's Ctrl-C sends it (to the process group), SIGTERM as
        systemd or kill(1) sends it (to the process)."""
        self.record()
        if sig == signal.SIGINT:
            os.killpg(self.popen.pid, sig)
        else:
            self.popen.send_signal(sig)

    def finish(self, timeout_s: float = 300) -> int:
        """The exit code, recording the tree while it stops."""
        deadline = time.monotonic() + timeout_s
        while self.popen.poll() is None:
            self.record()
            assert time.monotonic() < deadline, f"the run did not end in {timeout_s} s"
            time.sleep(0.2)
        return self.popen.returncode

    def left(self) -> list[str]:
        """What is still running of what the run started: the processes seen below it,
        and any process whose command line names its run directory."""
        here = {os.getpid(), *(p.pid for p in psutil.Process().parents())}
        found = [p for p in self.seen.values() if p.pid != self.popen.pid and running(p)]
        for p in psutil.process_iter(["cmdline"]):
            with contextlib.suppress(psutil.Error):
                if p.pid not in here and str(self.out) in " ".join(p.info["cmdline"] or []):
                    found.append(p)
        out = []
        for p in {p.pid: p for p in found if running(p)}.values():
            with contextlib.suppress(psutil.Error):
                out.append(f"{p.pid} {' '.join(p.cmdline())[:200]}")
        return out

    def output(self) -> str:
        err = self.stderr.read_text(errors="replace")[-3000:] if self.stderr.exists() else ""
        return f"--- stderr ---\n{err}\n{tails(self.out)}"

    def kill_all(self) -> None:
        """Everything still running of it (a failed test's leftovers). The processes
        seen are signalled as psutil saw them: a PID reused since is left alone."""
        stop_tree([self.popen], grace_s=10)
        for p in self.seen.values():
            with contextlib.suppress(psutil.Error):
                if running(p):
                    p.kill()


def started(out: Path, log_name: str, events: str) -> dict[str, int]:
    """``process -> pid`` of the ``EVENTS.started`` lines in ``logs/LOG_NAME``."""
    found: dict[str, int] = {}
    for line in (out / "logs" / log_name).read_text(errors="replace").splitlines():
        if line.startswith("{") and f'"{events}.started"' in line:
            e = json.loads(line)
            found[e["process"]] = e["pid"]
    return found


def kill_tree(pid: int) -> list[int]:
    """SIGKILL a process and everything below it at once: a site's host dying."""
    procs = tree(pid)
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.kill()
    return [p.pid for p in procs]


def rounds(out: Path) -> list[dict[str, Any]]:
    rows = (out / "server" / "rounds.jsonl").read_text().splitlines()
    return [json.loads(x) for x in rows if x.strip()]


# ------------------------------------------------------------ the checks both runtimes share
def signal_then_resume(
    tmp: Path,
    execution: str,
    mode: str,
    sig: int,
    runs: list[Run],
    local_run: Callable[[dict[str, Any]], Path],
) -> None:
    """``sig`` to the run's process group after round 2: exit 3 with the resume hint and
    nothing left running; ``--resume`` then ends on the master, rounds and figures of an
    uninterrupted local run."""
    from tests.runtimes.equivalence import figures, master

    config = experiment(tmp, execution, mode)
    out = tmp / "run"
    run = Run(config, out)
    runs.append(run)
    run.wait_round(2)
    run.interrupt(sig)
    rc = run.finish()
    assert rc == 3, run.output()
    assert "--resume" in run.stderr.read_text()
    assert run.left() == []
    assert not run.checkpoint(3).exists(), "the signal came too late to test a resume"

    again = Run(config, out, "--resume")
    runs.append(again)
    assert again.finish() == 0, again.output()
    assert again.left() == []
    local = local_run({"name": "fedavg"})
    assert master(out) == master(local)
    assert [r["round"] for r in rounds(out)] == [1, 2, 3]
    assert figures(out) == figures(local)


def site_killed_mid_round(
    tmp: Path, execution: str, min_sites: int | None, want: int, runs: list[Run], timeout_s: float
) -> str:
    """site-1's whole tree is killed once round 1 is in, in the deployment mode: the run
    ends with ``want`` in bounded time, nothing left running; by quorum (0) rounds 2-3 fold
    site-0 alone, else (5) the launch's one line names site-1 and round 1's checkpoint
    stands. Returns the launch log."""
    fl: dict[str, Any] = {"round_timeout_s": 20, "server": {"lease_s": 5}}
    if min_sites is not None:
        fl["min_sites"] = min_sites
    config = experiment(tmp, execution, "deployment", **fl)
    out = tmp / "run"
    run = Run(config, out)
    runs.append(run)
    run.wait_round(1)
    assert kill_tree(started(out, f"{execution}.log", execution)["site-1"])
    rc = run.finish(timeout_s=timeout_s)
    assert rc == want, run.output()
    assert run.left() == []
    launch_log = (out / "logs" / f"{execution}.log").read_text()
    if want == 0:
        got = rounds(out)
        assert [r["round"] for r in got] == [1, 2, 3]
        assert got[-1]["num_sites"] == 1  # site-0 alone, by quorum
    else:
        prefix = f"{execution}: the federation"
        line = next(x for x in launch_log.splitlines() if x.startswith(prefix))
        assert "1 of 2 sites left, quorum 2" in line and "site-1: gone in round 2" in line
        assert [r["round"] for r in rounds(out)] == [1]  # round 1's checkpoint stands
    return launch_log
