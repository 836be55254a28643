"""One experiment, every runtime: wall time per round and peak memory, to choose by.

    python bench/runtimes.py [--rounds 3] [--only local flower-simulation ...]
    python bench/runtimes.py --numpy-params 100000000 --only local flower-deployment ...

Runs the demo's experiment (tiny SmolVLA on the synthetic LIBERO-like dataset, 2 sites)
with `decent-vla run` under each runtime: our own (local), Flower's simulation and
deployment runtimes, NVFlare's simulator and POC mode; ``flower-deployment-per-message``
is Flower's deployment with the site's keeper off (``DVLA_SITE_KEEPER=off``: the backend
built in every message's ClientApp, as before runtimes/flower/keeper.py). With
``--numpy-params N`` the experiment is the numpy backend's one N-parameter tensor instead
(the transport alone, no policy to build). Every process a run starts carries
a marker in its environment, so the sampler finds them all, also those a runtime detaches
from its parent (Flower's SuperExec, NVFlare's workers). Printed per runtime: wall time of
the whole run, start-up (wall minus the rounds), mean round as the server measured it
(round opened to closed, rounds.jsonl), peak RSS of all its processes at once, and its
largest process. The final masters are compared too: every runtime must end with ours.
Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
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
    "local": ("local", None),
    "flower-simulation": ("flower", "simulation"),
    "flower-deployment": ("flower", "deployment"),
    "nvflare-simulation": ("nvflare", "simulation"),
    "nvflare-poc": ("nvflare", "deployment"),
    "flower-deployment-per-message": ("flower", "deployment"),
}
# Extra environment of a runtime's run.
ENV = {"flower-deployment-per-message": {"DVLA_SITE_KEEPER": "off"}}
MARK = "DVLA_BENCH_RUN"


class Sampler:
    """Peak RSS over the processes whose environment carries ``MARK=tag``."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.peak_total = 0
        self.peak_proc: dict[int, tuple[str, int]] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _mine(self) -> list[psutil.Process]:
        out = []
        for p in psutil.process_iter():
            try:
                if p.environ().get(MARK) == self.tag:
                    out.append(p)
            except psutil.Error:
                continue
        return out

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            total = 0
            for p in self._mine():
                try:
                    rss = p.memory_info().rss
                    name = _name(p.cmdline(), p.name())
                except psutil.Error:
                    continue
                total += rss
                top = self.peak_proc.get(p.pid, (name, 0))[1]
                self.peak_proc[p.pid] = (name, max(top, rss))
            self.peak_total = max(self.peak_total, total)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()

    def largest(self) -> tuple[str, int]:
        return max(self.peak_proc.values(), key=lambda v: v[1], default=("-", 0))


def _name(cmd: list[str], fallback: str) -> str:
    """A process's name for the table: its module (`python -m X`), script or program."""
    if len(cmd) > 2 and cmd[1] == "-m":
        return cmd[2].rsplit(".", 1)[-1]
    if len(cmd) > 1 and Path(cmd[0]).name.startswith("python"):
        return Path(cmd[1]).name
    return Path(cmd[0]).name if cmd else fallback


def _numpy(params: int) -> dict[str, Any]:
    """Two sites of the numpy backend with one ``params`` tensor: a round is the transport
    and the runtime's own cost (bench/transport.py's experiment)."""
    return {
        "backend": {"name": "numpy", "shapes": [[params]]},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"local_steps": 1},
        "server": {"done_grace_s": 5, "keep_checkpoints": 1},
    }


def _config(
    work: Path, assets: Path | None, rounds: int, execution: str, mode: str | None, params: int
) -> Path:
    if params:
        cfg = _numpy(params)
    else:
        assert assets is not None
        cfg = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())
        cfg["backend"]["pretrained"] = str(assets / "tiny-smolvla")
        cfg["data"]["repo_id"] = str(assets / "libero-synth")
    cfg["name"] = f"runtimes-{execution}-{mode or 'own'}"
    cfg["fl"]["rounds"] = rounds
    cfg["fl"]["execution"] = execution
    if mode is not None:
        cfg["fl"]["runtime_mode"] = mode
    p = work / f"{cfg['name']}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def one(name: str, work: Path, assets: Path | None, rounds: int, params: int) -> dict[str, Any]:
    execution, mode = RUNTIMES[name]
    config = _config(work, assets, rounds, execution, mode, params)
    out = work / name
    tag = uuid.uuid4().hex
    env = dict(os.environ, **{MARK: tag}, **ENV.get(name, {}))
    sampler = Sampler(tag)
    t0 = time.monotonic()
    r = subprocess.run(
        [str(BIN / "decent-vla"), "run", str(config), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        timeout=1800,
    )
    wall = time.monotonic() - t0
    sampler.stop()
    if r.returncode != 0:
        return {"name": name, "error": r.stderr.strip().splitlines()[-1:] or ["failed"]}
    rows = [json.loads(x) for x in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    rounds_s = [row["duration_s"] for row in rows]
    master = out / "server" / "checkpoints" / f"round-{rounds:06d}" / "master.safetensors"
    big_name, big_rss = sampler.largest()
    return {
        "name": name,
        "wall_s": wall,
        "startup_s": wall - sum(rounds_s),
        "round_s": sum(rounds_s) / len(rounds_s),
        "peak_mb": sampler.peak_total / 2**20,
        "processes": len(sampler.peak_proc),
        "largest": f"{big_name} {big_rss / 2**20:.0f}",
        "master": hashlib.sha256(master.read_bytes()).hexdigest()[:12],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", nargs="+", choices=list(RUNTIMES), default=list(RUNTIMES))
    ap.add_argument("--out", help="also write the table to this Markdown file")
    ap.add_argument(
        "--numpy-params",
        type=int,
        default=0,
        help="the numpy backend with one tensor of this many parameters instead of the demo",
    )
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from dvla.experiment.cli import ensure_demo_assets

    what = (
        f"numpy, {a.numpy_params:,} parameters, 2 sites, {a.rounds} rounds"
        if a.numpy_params
        else f"the demo experiment (tiny SmolVLA, 2 sites, {a.rounds} rounds)"
    )
    load0 = os.getloadavg()
    results = []
    with tempfile.TemporaryDirectory(prefix="dvla-runtimes-") as d:
        work = Path(d)
        assets = None if a.numpy_params else work / "assets"
        if assets is not None:
            ensure_demo_assets(assets)
        for name in a.only:
            print(f"running {name} ({a.rounds} rounds) ...", flush=True)
            results.append(one(name, work, assets, a.rounds, a.numpy_params))
    lines = [
        "| runtime | wall s | start-up s | round s | round / local | peak RSS MB (all processes) "
        "| processes | largest process MB | final master |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    base = next((x for x in results if x["name"] == "local" and "error" not in x), None)
    for x in results:
        if "error" in x:
            lines.append(f"| {x['name']} | failed: {x['error'][0]} | | | | | | | |")
            continue
        same = "" if base is None else (" = local" if x["master"] == base["master"] else " DIFFERS")
        ratio = f"{x['round_s'] / base['round_s']:.2f}x" if base is not None else "-"
        lines.append(
            f"| {x['name']} | {x['wall_s']:.1f} | {x['startup_s']:.1f} | {x['round_s']:.2f} "
            f"| {ratio} "
            f"| {x['peak_mb']:.0f} | {x['processes']} | {x['largest']} | {x['master']}{same} |"
        )
    table = "\n".join(lines)
    print("\n" + table)
    print(f"load average {load0} at the start, {os.getloadavg()} at the end")
    if a.out:
        Path(a.out).write_text(
            f"# bench/runtimes.py: {what} under every runtime\n\n{time.strftime('%Y-%m-%d')}, "
            f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.0f} at the end.\n\n"
            f"{table}\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
