"""A scope over Flower's 2 GiB message cap under Flower's simulation and NVFlare's simulator.

    python bench/big_scope.py [--params 1.1e9] [--rounds 1] [--message-mib 256]
                              [--only flower-simulation nvflare-simulation] [--out FILE]

Issue 30 item 2: a round's broadcast and each site's upload go in as many messages as the
message budget needs (runtimes/push/parts.py). The experiment is the numpy backend with one
tensor of ``--params`` parameters (1.1 B: 2.2 GB in bf16 each way), 2 sites, run by
``decent-vla run``. The sites are bench sites (bench/site.py's InstantBackend): their
float32 model is a file mapped into memory in their state directory and their training is
instant, because two numpy sites' fp32 copies (and their targets and trained copies) would
not fit in 24 GB beside the server's master. They are put in place of the numpy backend's
builder by a ``sitecustomize`` on PYTHONPATH, so the runtimes' own site processes (Ray
workers, NVFlare's simulator workers) build them.

Recorded per runtime: whether the run completed, the server side's peak RSS (VmHWM of the
process that holds the federation: Flower's launch process, which also runs the simulation
engine; NVFlare's simulator process) against the fp32 master, the mean round (rounds.jsonl),
the wall time, and the tasks the driver sent by kind (its ``push.messages`` log line).
Prints the table and writes it to ``--out``; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import psutil
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RUNTIMES = {
    "flower-simulation": ("flower", "simulation"),
    "nvflare-simulation": ("nvflare", "simulation"),
    "local": ("local", None),  # the gRPC runtime, for comparison
}
MARK = "DVLA_BENCH_BIG"
# What the command line of the process holding each runtime's server side contains (any
# one of them).
SERVER_SIDE = {
    "flower": ("dvla.runtimes.flower.launch",),
    "nvflare": ("nvflare.private.fed.app.simulator.simulator ",),
    "local": ("dvla.server", "dvla-server"),
}
# The bench site in place of the numpy backend, in every Python process of the run.
SITECUSTOMIZE = """
import os
if os.environ.get("DVLA_BENCH_INSTANT"):
    import importlib.util
    import dvla.client.backends.numpy_backend as _nb
    _spec = importlib.util.spec_from_file_location("dvla_bench_site", {site!r})
    _mod = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_mod)

    def build(exp, *, site_id, data, state_dir):
        return _mod.InstantBackend(exp.backend, site_id, state_dir, "file")

    _nb.build = build
"""
KV = re.compile(r"(\w+)=(\d+)")


# With --tracemalloc: the server side's peak of Python-traced memory (numpy arrays, bytes,
# framework objects; not native buffers such as gRPC's, Ray's or the C allocator's free
# lists), written every 0.5 s, so the table splits RSS into what Python holds and the rest.
TRACE_SNIPPET = """
import os as _os
_trace_to = _os.environ.get("DVLA_BENCH_TRACE_FILE")
if _trace_to:
    _cmd = open("/proc/self/cmdline", "rb").read().replace(b"\\0", b" ").decode()
    if any(m in _cmd for m in %r):
        import threading as _th
        import tracemalloc as _tm

        _tm.start(1)

        def _write_peak():
            while True:
                _th.Event().wait(0.5)
                with open(_trace_to, "w") as _f:
                    _f.write(str(_tm.get_traced_memory()[1]))

        _th.Thread(target=_write_peak, daemon=True).start()
"""


class Peaks:
    """Each marked process's VmHWM (its own peak RSS, so a poll misses nothing while the
    process lives) and command line."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.hwm: dict[int, tuple[str, int]] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            for p in psutil.process_iter():
                try:
                    if p.environ().get(MARK) != self.tag:
                        continue
                    status = Path(f"/proc/{p.pid}/status").read_text()
                    cmd = " ".join(p.cmdline())
                except (psutil.Error, OSError):
                    continue
                m = re.search(r"VmHWM:\s+(\d+) kB", status)
                if m:
                    top = max(self.hwm.get(p.pid, ("", 0))[1], int(m.group(1)) * 1024)
                    self.hwm[p.pid] = (cmd, top)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()

    def server(self, execution: str) -> int:
        """The peak of the process that holds the federation's server side."""
        want = SERVER_SIDE[execution]
        found = [rss for cmd, rss in self.hwm.values() if any(m in cmd for m in want)]
        return max(found, default=0)


def _experiment(work: Path, name: str, params: int, rounds: int) -> Path:
    execution, mode = RUNTIMES[name]
    cfg: dict[str, Any] = {
        "name": f"big-scope-{name}",
        "backend": {"name": "numpy", "shapes": [[params]]},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": rounds, "local_steps": 1, "execution": execution},
        "server": {"done_grace_s": 5, "keep_checkpoints": 1},
    }
    if mode is not None:
        cfg["fl"]["runtime_mode"] = mode
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _event(out: Path, name: str) -> dict[str, Any]:
    """The first ``name`` event in the run's logs (JSON or key=value lines), or {}."""
    for p in sorted((out / "logs").glob("*.log")):
        for line in p.read_text(errors="replace").splitlines():
            if name in line:
                event: dict[str, Any] = (
                    json.loads(line) if line.startswith("{") else dict(KV.findall(line))
                )
                return event
    return {}


def _messages(out: Path) -> dict[str, int]:
    event = _event(out, "push.messages")
    return {k: int(event.get(k, 0)) for k in ("join", "work", "part", "pull")} if event else {}


def _message_mib(out: Path) -> float:
    """The message budget the driver chose (push.started), in MiB; NaN where not logged."""
    got = _event(out, "push.started").get("message_bytes")
    return int(got) / 2**20 if got is not None else float("nan")


def one(
    name: str, work: Path, params: int, rounds: int, budget: int | None, trace: bool = False
) -> dict[str, Any]:
    inject = work / "inject"
    inject.mkdir(exist_ok=True)
    (inject / "sitecustomize.py").write_text(
        SITECUSTOMIZE.format(site=str(ROOT / "bench" / "site.py"))
        + TRACE_SNIPPET % ([m for markers in SERVER_SIDE.values() for m in markers],)
    )
    traced = work / "traced-peak"
    out = work / name
    tag = uuid.uuid4().hex
    env = dict(
        os.environ,
        **{MARK: tag, "DVLA_BENCH_INSTANT": "1", "OMP_NUM_THREADS": "1"},
        PYTHONPATH=os.pathsep.join([str(inject), *filter(None, [os.environ.get("PYTHONPATH")])]),
    )
    if budget is not None:
        env["DVLA_PUSH_MESSAGE_BYTES"] = str(budget)
    if trace:
        env["DVLA_BENCH_TRACE_FILE"] = str(traced)
    peaks = Peaks(tag)
    t0 = time.monotonic()
    r = subprocess.run(
        [str(BIN / "decent-vla"), "run", str(_experiment(work, name, params, rounds)),
         "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        timeout=7200,
    )  # fmt: skip
    wall = time.monotonic() - t0
    peaks.stop()
    execution = RUNTIMES[name][0]
    result: dict[str, Any] = {
        "name": name,
        "wall_s": wall,
        "server_peak_mb": peaks.server(execution) / 2**20,
        "messages": _messages(out),
        "message_mib": _message_mib(out),
        "load": os.getloadavg()[0],
    }
    if trace:
        got = traced.read_text() if traced.exists() else ""
        result["traced_peak_mb"] = int(got) / 2**20 if got.isdigit() else float("nan")
    rows_path = out / "server" / "rounds.jsonl"
    rows = [json.loads(x) for x in rows_path.read_text().splitlines()] if rows_path.exists() else []
    result["rounds_done"] = len(rows)
    result["round_s"] = sum(x["duration_s"] for x in rows) / len(rows) if rows else float("nan")
    result["completed"] = r.returncode == 0 and len(rows) == rounds
    if r.returncode != 0:
        result["error"] = (r.stderr.strip().splitlines() or ["failed"])[-1][:200]
    return result


def _mb(value: float | None) -> str:
    """A figure in MB, or "-" where it was not recorded (a process tracemalloc missed)."""
    return "-" if value is None or math.isnan(value) else f"{value:.0f}"


def _table(results: list[dict[str, Any]], master_mb: float) -> str:
    traced = any("traced_peak_mb" in x for x in results)
    lines = [
        "| runtime | completed | round s | wall s | server peak RSS MB | over master MB "
        "| within master + 1 GB | message MiB | tasks sent (join/work/part/pull) | load at end |"
        + (" Python-traced peak MB |" if traced else ""),
        "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if traced else ""),
    ]
    for x in results:
        m = x["messages"]
        sent = "/".join(str(m.get(k, "-")) for k in ("join", "work", "part", "pull")) if m else "-"
        over = x["server_peak_mb"] - master_mb
        ok = "yes" if over <= 1024 else "no"
        done = "yes" if x["completed"] else f"no: {x.get('error', 'rounds missing')}"
        lines.append(
            f"| {x['name']} | {done} | {x['round_s']:.1f} | {x['wall_s']:.0f} "
            f"| {x['server_peak_mb']:.0f} | {over:.0f} | {ok} | {_mb(x.get('message_mib'))} "
            f"| {sent} | {x['load']:.1f} |"
            + (f" {_mb(x.get('traced_peak_mb'))} |" if traced else "")
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", type=float, default=1.1e9)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument(
        "--message-mib",
        type=float,
        help="the message budget (DVLA_PUSH_MESSAGE_BYTES) in MiB; default: the driver's",
    )
    ap.add_argument(
        "--only",
        nargs="+",
        choices=list(RUNTIMES),
        default=["flower-simulation", "nvflare-simulation"],
    )
    ap.add_argument("--out", type=Path, help="write the table to this Markdown file")
    ap.add_argument("--keep", type=Path, help="keep the runs under this directory")
    ap.add_argument(
        "--tracemalloc",
        action="store_true",
        help="also record the server side's peak of Python-traced memory (slower)",
    )
    a = ap.parse_args()
    params = int(a.params)
    budget = int(a.message_mib * 2**20) if a.message_mib else None
    master_mb = params * 4 / 2**20
    print(
        f"numpy scope of {params:,} parameters: fp32 master {master_mb:.0f} MB, "
        f"{params * 2 / 1e9:.2f} GB bf16 each way per site; load {os.getloadavg()}",
        flush=True,
    )
    results = []
    for name in a.only:
        print(f"running {name} ...", flush=True)
        if a.keep is not None:
            d = a.keep / name
            d.mkdir(parents=True, exist_ok=False)
            results.append(one(name, d, params, a.rounds, budget, a.tracemalloc))
        else:
            with tempfile.TemporaryDirectory(prefix="dvla-big-") as t:
                results.append(one(name, Path(t), params, a.rounds, budget, a.tracemalloc))
        print(json.dumps(results[-1]), flush=True)
    table = _table(results, master_mb)
    print("\n" + table)
    if a.out:
        used = (
            f"message budget {budget / 2**20:.0f} MiB (DVLA_PUSH_MESSAGE_BYTES)"
            if budget
            else "message budget as the driver sized it (runtimes/push/parts.py)"
        )
        a.out.write_text(
            f"# bench/big_scope.py: a scope over Flower's 2 GiB message cap\n\n"
            f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, "
            f"{psutil.virtual_memory().total / 2**30:.0f} GiB RAM. numpy backend, one tensor "
            f"of {params:,} parameters ({params * 2 / 1e9:.2f} GB bf16 each way per site, fp32 "
            f"master {master_mb:.0f} MB), 2 bench sites (mapped-file models, instant "
            f"training), {a.rounds} round(s), {used}.\n"
            f"Server peak RSS: VmHWM of the process holding the federation (Flower: the "
            f"launch process with the simulation engine; NVFlare: the simulator process)."
            + (
                " Python-traced peak: tracemalloc's peak in that process (arrays, bytes and"
                " framework objects; the rest of the RSS is native: the frameworks' C++"
                " buffers and the C allocator's free lists)."
                if a.tracemalloc
                else ""
            )
            + "\n\n"
            f"{table}\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
