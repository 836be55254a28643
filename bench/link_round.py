"""dvla rounds over an emulated real link (issue 15, item 4).

    python bench/link_round.py [--params 10000000] [--rounds 4]

A real dvla-server and two dvla-client processes (numpy backend, FedAvg); each site
reaches the server through its own link emulator (bench/link.py: a userspace relay with a
rate and a one-way delay). Printed per link: the mean round time, the bytes on the wire
per site and round, and two floors:

    link floor = (a site's wire bytes down + up) / rate + 3 RTT
    serial floor = link floor + the loopback round of the same run

(the three round trips are the plan's long poll answering, the download's request and
the upload's acknowledgement; the loopback round is the compute, encode, aggregation
and checkpoint a link cannot remove; a round that overlaps them fully would reach the
link floor). Target: round <= 1.15 x the link floor where the link, not the CPU, is the
bottleneck. Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import yaml

from dvla.common.state_layout import StateLayout

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from link import LinkEmulator  # noqa: E402

from tests.procs import Proc, start_client, start_server  # noqa: E402

LINKS = [("loopback", None, 0.0), ("1 Gbit/s, 40 ms RTT", 1e9, 0.020),
         ("100 Mbit/s, 80 ms RTT", 100e6, 0.040)]  # fmt: skip
ROUND_TRIPS = 3


def _config(work: Path, params: int, rounds: int) -> Path:
    cfg = {
        "name": "link-bench",
        "backend": {"name": "numpy", "shapes": [[params]], "seed": 0},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": rounds, "local_steps": 1},
        "server": {"done_grace_s": 5},
    }
    p = work / "exp.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def run(work: Path, params: int, rounds: int, rate: float | None, delay: float) -> dict:  # type: ignore[type-arg]
    work.mkdir(parents=True)
    server = start_server(_config(work, params, rounds), work / "server", work, timeout_s=300)
    links: list[LinkEmulator] = []
    sites: list[Proc] = []
    try:
        for sid in ("site-0", "site-1"):
            address = server.ready["grpc_address"]
            if rate is not None:
                links.append(LinkEmulator(address, rate, delay).start())
                address = links[-1].address
            sites.append(start_client(address, sid, work / sid, work, timeout_s=300))
        for p in [*sites, server]:
            p.wait(timeout=3600)
    finally:
        for p in [*sites, server]:
            p.kill()
        for link in links:
            link.stop()
    rows = [
        json.loads(x) for x in StateLayout(work / "server").rounds_jsonl.read_text().splitlines()
    ]
    per_site = [(r["bytes_up_wire"] + r["bytes_down_wire"]) / r["num_sites"] for r in rows]
    return {
        "round_s": sum(r["duration_s"] for r in rows) / len(rows),
        "site_wire": sum(per_site) / len(per_site),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", type=int, default=10_000_000)
    p.add_argument("--rounds", type=int, default=4)
    args = p.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="dvla-link-") as d:
        for i, (name, rate, delay) in enumerate(LINKS):
            results.append(
                (name, rate, delay, run(Path(d) / str(i), args.params, args.rounds, rate, delay))
            )
    base = results[0][3]["round_s"]
    print(f"\n{args.params / 1e6:.0f} M params, 2 sites (a link each), {args.rounds} rounds")
    print(
        "| link | round (s) | wire per site and round | link floor (s) | round / link floor "
        "| round / serial floor |"
    )
    print("|---|---|---|---|---|---|")
    for name, rate, delay, r in results[1:]:
        floor = r["site_wire"] * 8 / rate + ROUND_TRIPS * 2 * delay
        print(
            f"| {name} | {r['round_s']:.2f} | {r['site_wire'] / 1e6:.1f} MB | {floor:.2f} | "
            f"{r['round_s'] / floor:.2f}x | {r['round_s'] / (floor + base):.2f}x |"
        )
    print(f"loopback round of the same run (compute, no link): {base:.2f} s")


if __name__ == "__main__":
    main()
