"""Flower beside dvla (issue 15 item 3): the same float32 FedAvg rounds through each
system's own deployment runtime on loopback, 2 clients that train instantly. Prints one
table and writes it to bench/results/peer_flower.md; asserts nothing.

    python bench/peer_flower.py [--params 100e6 300e6] [--rounds 3]
                                [--skip-flower] [--skip-dvla] [--skip-ceiling] [--no-relay]

Flower 1.42.0 (bench/flower_runtime.py) runs from its own venv, .dvla/flower-peer, made
on first use with pyenv's Python 3.12.1: one flower-superlink and two flower-supernodes,
--insecure, on free 127.0.0.1 ports, running the hand-written app in bench/flower_peer
(its ServerApp stamps each round into a file); its wire bytes are counted by a relay
between each SuperNode and the SuperLink. dvla runs bench/transport.py's federation: a
dvla-server and 2 bench sites with its default codec; its wire bytes are the server's
own counts.

Memory: the servers' and sites' peak resident sets. A dvla side is one process, its
VmHWM; a Flower side is several (the SuperLink or SuperNode, the SuperExec and the
ServerApp or ClientApp processes it spawns), summed at each 0.2 s sample, the largest
sum kept (each process's own VmHWM is printed too). s/round comes from the servers' own
stamps (Flower's ServerApp, dvla's round.opened events); steady state from round 3, as
in transport.py. A dvla round's phases come from its server's and sites' logs.

The ceiling (issue 30 item 3): after each dvla case, bench/grpc_ceiling.py moves that
case's wire bytes per round (each site's download, then its upload, the sites at once) in
messages of its mean chunk size, over raw gRPC streams between a server process and 2
client processes, with dvla's channel options: what this machine's gRPC can do at best
with those bytes. dvla's round and its transfer phase are reported against it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from datetime import date, datetime
from pathlib import Path
from typing import Any

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flower_runtime import SITES, TreeWatch, flower_case, flower_venv, say, tail
from grpc_ceiling import ceiling_round
from transport import STEADY_ROUND, _mean, federation_round

from dvla.common.logs import read_json_events
from dvla.common.procs import stop_tree

RESULTS = Path(__file__).resolve().parent / "results"
NOTES = """\
Both systems run their deployment runtime on loopback, one server and 2 sites, FedAvg
over one float32 tensor; clients train instantly. Flower (bench/flower_peer) sends fp32
arrays both ways and its ClientApp returns what it got, moved by a per-node step so
that every 5 MiB chunk differs (Flower uploads only the content-addressed chunks the
SuperLink lacks). dvla (bench/transport.py) sends bf16 deltas with its default codec
(zstd after a byte shuffle) and keeps a fp32 master and a checkpoint per round, written
beside the next round. Its bench sites hold their model in memory, as Flower's ClientApp
and a torch backend do (transport.py's default, a mapped file, is for payloads that do not
fit in RAM: its dirty pages cost writeback on every round). Flower
runs with its shipped polling intervals (a SuperNode pulls every 3 s when idle, the
ServerApp every 3 s while it waits for replies). Its wire bytes are the relay's counts
between the SuperNodes and the SuperLink, both directions (bench/link.py, no rate
limit; the relay costs the machine CPU, so Flower's times are a little pessimistic);
dvla's are its server's counts. Memory in MiB: a dvla side is one process (its VmHWM);
a Flower side is the largest sum of its processes' resident sets at one 0.2 s sample
(SuperLink, SuperExec, ServerApp; SuperNode, SuperExec, ClientApp). Wire in MB (10^6
bytes) per round, both sites together."""


# ---- dvla ------------------------------------------------------------------------------

PHASES = [
    ("download", "download of the global model (per site; the sites run concurrently)"),
    ("upload", "upload, the server verifying each chunk as it lands (per site)"),
    ("spool", "of which: delta cast to bf16 and spooled, beside the upload (per site)"),
    ("sites", "round opened -> last upload committed"),
    ("aggregate", "aggregate into the fp32 master"),
    ("close", "round bookkeeping"),
    ("broadcast", "fold -> next round open (none after the last round)"),
    ("cycle", "round cycle = s/round"),
    ("encode", "the broadcast's encode, beside the round's downloads and checkpoint write"),
    ("checkpoint", "checkpoint write, beside the next round (not in the cycle but the last)"),
]


def dvla_case(params: int, rounds: int) -> dict[str, Any]:
    """bench/transport.py's federation, followed round by round, and its round phases."""
    with tempfile.TemporaryDirectory(prefix="dvla-peer-") as d:
        work = Path(d)
        got: dict[str, Any] = {}
        fed = threading.Thread(
            target=lambda: got.update(
                federation_round(params, rounds, work, SITES, site_model="memory")
            ),
            daemon=True,
        )
        # All of this process's children: the server and sites federation_round starts.
        watch = TreeWatch({"dvla": os.getpid()}, with_roots=False)
        t0 = time.time()
        fed.start()
        try:
            _follow_rounds(work / "server" / "rounds.jsonl", params, rounds, fed)
        finally:
            if fed.is_alive():  # interrupted: stop the daemons federation_round started
                stop_tree([p.pid for p in psutil.Process().children()], grace_s=10)
                fed.join(30)
            watch.stop()
        if not got:
            logs = "\n".join(tail(p) for p in sorted(work.glob("*.log")))
            raise RuntimeError(f"the dvla federation failed\n{logs}")
        wall = time.time() - t0
        phases = round_phases(work, rounds)
    return {
        "round_all_s": got["round_all_s"],
        "round_s": got["round_s"],
        "wall_s": wall,
        "wire_mb_round": got["wire_bytes_round"] / 1e6,
        "server_mb": got["peak_rss_mb"],
        "site_mb": got["site_rss_mb"],
        "all_mb": watch.all / 1024,
        # Process CPU seconds of a steady round, server and sites together (robust to load).
        "cpu_s_round": got["server_cpu_s"] + SITES * got["site_cpu_s"],
        "server_cpu_s": got["server_cpu_s"],
        "site_cpu_s": got["site_cpu_s"],
        "wire_down_round": got["wire_down_round"],
        "wire_up_round": got["wire_up_round"],
        "chunks_per_stream": -(-2 * params // got["chunk_size_bytes"]),  # bf16 raw bytes
        "server_largest": f"dvla-server {got['peak_rss_mb']:.0f}",
        "site_largest": f"site {got['site_rss_mb']:.0f} (anon {got['site_anon_mb']:.0f})",
        "phases": phases,
    }


def ceiling_case(dvla: dict[str, Any], repeats: int = 3) -> dict[str, Any]:
    """Raw gRPC moving the dvla case's wire bytes per round (bench/grpc_ceiling.py): per
    site its share of each direction, in messages of the mean wire chunk."""
    down = int(dvla["wire_down_round"] / SITES)
    up = int(dvla["wire_up_round"] / SITES)
    chunk = max(1, int((down + up) / (2 * dvla["chunks_per_stream"])))
    return ceiling_round(down, up, chunk, SITES, repeats)


def _follow_rounds(path: Path, params: int, rounds: int, fed: threading.Thread) -> None:
    seen = 0
    while fed.is_alive():
        lines = path.read_text().split("\n")[:-1] if path.exists() else []
        for row in map(json.loads, lines[seen:]):
            say(f"  dvla {params / 1e6:.0f}M round {row['round']}/{rounds}: "
                f"aggregated {row['duration_s']:.1f} s after it opened, wire "
                f"{(row['bytes_up_wire'] + row['bytes_down_wire']) / 1e6:.0f} MB")  # fmt: skip
        seen = len(lines)
        fed.join(0.5)


def round_phases(work: Path, rounds: int) -> dict[str, list[float]]:
    """Each round's phases (PHASES), in seconds, from the server's and sites' logs and
    the server's rounds.jsonl."""

    def stamp(e: dict[str, Any]) -> float:
        return datetime.fromisoformat(e["timestamp"]).timestamp()

    server = read_json_events(work / "server.log")
    sites = [e for i in range(SITES) for e in read_json_events(work / f"site-{i}.log")]
    rows = {
        r["round"]: r
        for r in map(json.loads, (work / "server" / "rounds.jsonl").read_text().splitlines())
    }
    at = {(e["event"], e.get("round")): stamp(e) for e in server}
    encode = {e["round"]: e["seconds"] for e in server if e.get("event") == "broadcast.encoded"}
    committed: dict[int, float] = {}
    for e in server:
        if e.get("event") == "upload.committed" and e.get("kind") == "delta":
            committed[e["round"]] = max(committed.get(e["round"], 0.0), stamp(e))
    out: dict[str, list[float]] = {k: [] for k, _ in PHASES}
    for r in range(1, rounds + 1):
        opened, written, row = at[("round.opened", r)], at[("checkpoint.written", r)], rows[r]
        folded = at[("round.folded", r)]
        # The last round's cycle ends with its checkpoint: the run is over only then.
        nxt = at.get(("round.opened", r + 1), written)
        sites_s = committed[r] - opened

        def per_site(event: str, r: int = r) -> float:
            return _mean(e["seconds"] for e in sites if e.get("event") == event and e["round"] == r)

        got = {
            "download": per_site("download.done"),
            "spool": per_site("delta.spooled"),
            "upload": per_site("upload.done"),
            "sites": sites_s,
            "aggregate": row["aggregation_s"],
            # Log stamps against the server's perf_counter: a residual, floored at 0.
            "close": max(0.0, row["duration_s"] - sites_s - row["aggregation_s"]),
            "checkpoint": written - folded,
            "broadcast": max(0.0, nxt - folded) if r < rounds else 0.0,
            "cycle": nxt - opened,
            "encode": encode.get(r, float("nan")),
        }
        for k, v in got.items():
            out[k].append(v)
    return out


# ---- the report ------------------------------------------------------------------------


def _cell(r: dict[str, Any] | None, key: str, fmt: str = ".1f") -> str:
    return format(r[key], fmt) if r else "-"


def _ratio(f: dict[str, Any] | None, v: dict[str, Any] | None, key: str) -> str:
    return f"{f[key] / v[key]:.1f}x" if f and v else "-"


def report(results: dict[int, dict[str, Any]], rounds: int) -> list[str]:
    steady = f"steady: round {STEADY_ROUND}+" if rounds >= STEADY_ROUND else "steady: last"
    out = [
        f"| params | Flower s/round (all) | Flower s/round ({steady}) | dvla s/round (all) "
        f"| dvla s/round ({steady}) | Flower/dvla (all) | Flower/dvla (steady) "
        "| Flower server MiB | Flower site MiB | dvla server MiB | dvla site MiB "
        "| Flower wire MB/round | dvla wire MB/round |",
        "|" + "---|" * 13,
    ]
    for params, got in results.items():
        f, v = got.get("flower"), got.get("dvla")
        out.append(
            f"| {params / 1e6:.0f} M | {_cell(f, 'round_all_s')} | {_cell(f, 'round_s')} "
            f"| {_cell(v, 'round_all_s')} | {_cell(v, 'round_s')} "
            f"| {_ratio(f, v, 'round_all_s')} | {_ratio(f, v, 'round_s')} "
            f"| {_cell(f, 'server_mb', '.0f')} | {_cell(f, 'site_mb', '.0f')} "
            f"| {_cell(v, 'server_mb', '.0f')} | {_cell(v, 'site_mb', '.0f')} "
            f"| {_cell(f, 'wire_mb_round', '.0f')} | {_cell(v, 'wire_mb_round', '.0f')} |"
        )
    out += ["", "Per run: wall time of the whole run (start to last round), the largest "
            "process of each side (its VmHWM, MiB) and all processes together (the largest sum "
            "of their resident sets at one sample, MiB):", ""]  # fmt: skip
    for params, got in results.items():
        for system, r in got.items():
            if system == "ceiling":
                continue
            out.append(
                f"- {params / 1e6:.0f} M {system}: run {r['wall_s']:.0f} s; server side: "
                f"largest {r['server_largest']}; site side: largest {r['site_largest']}; "
                f"all processes {r['all_mb']:.0f}"
            )
    return out + _ceiling_table(results) + _phase_table(results)


def _ceiling_table(results: dict[int, dict[str, Any]]) -> list[str]:
    runs = [(p, got["dvla"], got["ceiling"]) for p, got in results.items() if "ceiling" in got]
    if not runs:
        return []
    out = ["", "dvla against this machine's ceiling: raw gRPC streams moving the round's wire "
           "bytes (each site's download, then its upload, both sites at once; messages of "
           "dvla's mean wire chunk; server and 2 clients in processes of their own; median "
           "of 3 rounds, after a warm-up). CPU-s: process CPU time of all the processes per "
           "(steady) round.", "",
           "| params | wire MB/round | chunk MB | raw gRPC s/round | raw gRPC GB/s "
           "| raw gRPC CPU-s/round | dvla s/round (steady) | dvla/ceiling (steady) "
           "| dvla opened -> last commit (steady) | that/ceiling | dvla CPU-s/round "
           "(server + 2 sites) |",
           "|" + "---|" * 11]  # fmt: skip
    for params, v, c in runs:
        sites = v["phases"]["sites"]
        sites_s = _mean(sites[STEADY_ROUND - 1 :] or sites[-1:])
        out.append(
            f"| {params / 1e6:.0f} M | {c['wire_bytes'] / 1e6:.0f} | {c['chunk_bytes'] / 1e6:.2f} "
            f"| {c['seconds']:.2f} | {c['gbps']:.2f} | {c['cpu_s']:.2f} | {v['round_s']:.2f} "
            f"| {v['round_s'] / c['seconds']:.1f}x | {sites_s:.2f} "
            f"| {sites_s / c['seconds']:.1f}x | {v['cpu_s_round']:.2f} "
            f"({v['server_cpu_s']:.2f} + 2 x {v['site_cpu_s']:.2f}) |"
        )
    return out


def _phase_table(results: dict[int, dict[str, Any]]) -> list[str]:
    runs = [(p, got["dvla"]["phases"]) for p, got in results.items() if "dvla" in got]
    if not runs:
        return []
    out = ["", "Where a dvla round's time goes (s; mean of all rounds / steady state):", "",
           "| phase | " + " | ".join(f"{p / 1e6:.0f} M all | {p / 1e6:.0f} M steady"
                                     for p, _ in runs) + " |",
           "|---|" + "---|---|" * len(runs)]  # fmt: skip
    for key, label in PHASES:
        cells = []
        for _, ph in runs:
            xs = ph[key]
            tail = xs[STEADY_ROUND - 1 :] or xs[-1:]
            cells += [f"{_mean(xs):.2f}", f"{_mean(tail):.2f}"]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", nargs="+", type=float, default=[100e6, 300e6])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--skip-flower", action="store_true")
    ap.add_argument("--skip-dvla", action="store_true")
    ap.add_argument(
        "--skip-ceiling",
        action="store_true",
        help="no raw gRPC ceiling after each dvla case (bench/grpc_ceiling.py)",
    )
    ap.add_argument(
        "--no-relay",
        action="store_true",
        help="SuperNodes dial the SuperLink directly (no wire bytes)",
    )
    ap.add_argument("--out", type=Path, default=RESULTS / "peer_flower.md")
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    loads = [load0]
    results: dict[int, dict[str, Any]] = {int(p): {} for p in a.params}
    bin_dir = None if a.skip_flower else flower_venv()
    # Each size's two systems back to back: on a shared machine their ratio then
    # compares runs under about the same load.
    for params, got in results.items():
        if bin_dir is not None:
            say(f"flower {params / 1e6:.0f}M: superlink + {SITES} supernodes, {a.rounds} rounds")
            got["flower"] = flower_case(bin_dir, params, a.rounds, not a.no_relay)
            loads.append(os.getloadavg()[0])
        if not a.skip_dvla:
            say(f"dvla {params / 1e6:.0f}M: dvla-server + {SITES} bench sites, {a.rounds} rounds")
            got["dvla"] = dvla_case(params, a.rounds)
            loads.append(os.getloadavg()[0])
            if not a.skip_ceiling:  # right after its dvla case: about the same load
                say(f"raw gRPC ceiling {params / 1e6:.0f}M: the dvla round's wire bytes")
                got["ceiling"] = ceiling_case(got["dvla"])
                loads.append(os.getloadavg()[0])
    lines = report(results, a.rounds)
    say("\n".join(lines))
    load = (
        f"load average {load0:.1f} at the start, {max(loads):.1f} at most between cases, "
        f"on {os.cpu_count()} cores"
    )
    a.out.write_text(
        "# Flower 1.42 beside dvla: transport-only rounds (2 clients, FedAvg, float32)\n\n"
        f"`{' '.join(['python bench/peer_flower.py', *sys.argv[1:]])}`, {date.today()}, "
        f"{load} (a shared machine: times, and their ratios, move with the load).\n\n"
        + NOTES
        + "\n\n"
        + "\n".join(lines)
        + "\n"
    )
    say(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
