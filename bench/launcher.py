"""Launcher overhead: `decent-vla run` against the same daemons started by hand.

    python bench/launcher.py [--rounds 4]

Both runs federate the demo's tiny SmolVLA on the synthetic dataset (2 sites). Printed:
time from start to the first round opened, mean round cycle (round opened to the next
round opened) and the per-round time the launcher adds beyond the server's rounds. The
baseline is measured in the same run. Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from dvla.common.logs import read_json_events  # noqa: E402
from dvla.common.supervisor import Supervisor  # noqa: E402

BIN = Path(sys.executable).parent


def _timeline(server_log: Path, t0_unix: float) -> tuple[float, list[float], float]:
    """(first round opened - start, round cycles, last checkpoint - start) in seconds."""
    opened, written = {}, {}
    for e in read_json_events(server_log):
        ts = datetime.fromisoformat(e["timestamp"]).timestamp()
        if e.get("event") == "round.opened":
            opened[e["round"]] = ts
        elif e.get("event") == "checkpoint.written":
            written[e["round"]] = ts
    rounds = sorted(opened)
    cycles = [opened[r + 1] - opened[r] for r in rounds if r + 1 in opened]
    cycles.append(written[rounds[-1]] - opened[rounds[-1]])
    return opened[rounds[0]] - t0_unix, cycles, written[rounds[-1]] - t0_unix


def _config(work: Path, assets: Path, rounds: int) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())
    cfg["backend"]["pretrained"] = str(assets / "tiny-smolvla")
    cfg["data"]["repo_id"] = str(assets / "libero-synth")
    cfg["fl"]["rounds"] = rounds
    p = work / "exp.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def by_hand(config: Path, work: Path) -> tuple[float, float, list[float]]:
    """Server + 2 sites started directly (the partition file made beforehand)."""
    from dvla.common.config import load_config
    from dvla.experiment.plan import make_partition

    part = make_partition(load_config(config))
    assert part is not None
    (work / "partition.json").write_text(part.to_json())
    t0 = time.time()
    ready = work / "ready.json"
    sup = Supervisor(work, append=False)  # WORK/server.log, WORK/site-K.log
    srv = sup.spawn(
        "server",
        [
            str(BIN / "dvla-server"),
            "--config",
            str(config),
            "--listen",
            "127.0.0.1:0",
            "--state-dir",
            str(work / "server"),
            "--ready-file",
            str(ready),
            "--insecure",
            # What `decent-vla run` passes too: the split the server serves, and the site
            # that seeds the scope (the demo config pins none).
            "--partition",
            str(work / "partition.json"),
            "--bootstrap-site",
            "site-0",
        ],
        session=False,
        ready_file=ready,
    )
    with sup:
        addr = srv.wait_ready(60)["grpc_address"]
        sites = [
            sup.spawn(
                s,
                [
                    str(BIN / "dvla-client"),
                    "--server",
                    addr,
                    "--site-id",
                    s,
                    "--state-dir",
                    str(work / s),
                    "--partition",
                    str(work / "partition.json"),
                    "--insecure",
                ],
                session=False,
            )
            for s in ("site-0", "site-1")
        ]
        for p in (*sites, srv):
            p.wait(timeout=900)
        wall = time.time() - t0  # before the (no-op) stop of the exited trees
    first, cycles, _ = _timeline(work / "server.log", t0)
    return first, wall, cycles


def launched(config: Path, work: Path) -> tuple[float, float, list[float]]:
    t0 = time.time()
    subprocess.run(
        [str(BIN / "decent-vla"), "run", str(config), "--out", str(work / "run")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        check=True,
        timeout=900,
    )
    wall = time.time() - t0
    first, cycles, _ = _timeline(work / "run" / "logs" / "server.log", t0)
    return first, wall, cycles


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()
    from dvla.experiment.cli import ensure_demo_assets

    with tempfile.TemporaryDirectory(prefix="dvla-bench-") as d:
        work = Path(d)
        assets = work / "assets"
        ensure_demo_assets(assets)
        config = _config(work, assets, a.rounds)
        (work / "hand").mkdir()
        (work / "run").mkdir()
        h_first, h_wall, h_cycles = by_hand(config, work / "hand")
        l_first, l_wall, l_cycles = launched(config, work / "run")
    h_round = sum(h_cycles) / len(h_cycles)
    l_round = sum(l_cycles) / len(l_cycles)
    h_tail = h_wall - h_first - sum(h_cycles)
    l_tail = l_wall - l_first - sum(l_cycles)
    print(f"{'':<28} {'by hand':>9} {'decent-vla':>10} {'overhead':>9}")
    print(
        f"{'start -> round 1 opened, s':<28} {h_first:>9.2f} {l_first:>10.2f} "
        f"{l_first - h_first:>9.2f}"
    )
    print(f"{'mean round cycle, s':<28} {h_round:>9.2f} {l_round:>10.2f} {l_round - h_round:>9.2f}")
    print(f"{'after the last round, s':<28} {h_tail:>9.2f} {l_tail:>10.2f} {l_tail - h_tail:>9.2f}")
    per_round = (l_round - h_round) / h_round * 100
    print(
        f"launcher overhead per round: {per_round:+.1f}% of the demo's round "
        f"({h_round:.2f} s); after the run it also exports the final policy"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
