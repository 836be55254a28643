"""Transport benchmark: a real dvla-server and 2 sites on loopback, beside the raw gRPC
ceiling measured in the same run. Prints figures; asserts nothing.

    python bench/transport.py [--params 100e6 400e6] [--rounds 2]

Per scope size: upload and download throughput per stream (raw bytes / stream seconds),
wire/raw byte ratio, aggregation throughput, round time (communication + aggregation,
i.e. the server's round wall time; the bench sites train instantly) and the server's
peak RSS against its fp32 master.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dvla.common.logs import read_json_events
from dvla.common.readyfile import wait_ready_file
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, SERVER_OPTIONS

MSG = 4 * 1024 * 1024
BIN = Path(sys.executable).parent


def raw_grpc_ceiling(total_bytes: int = 1 << 30) -> float:
    """GB/s of one client-streaming call of 4 MiB byte messages, no protobuf."""
    got = {"n": 0}

    def sink(it, ctx):  # type: ignore[no-untyped-def]
        for m in it:
            got["n"] += len(m)
        return b"ok"

    handler = grpc.method_handlers_generic_handler(
        "bench.Raw", {"Sink": grpc.stream_unary_rpc_method_handler(sink)}
    )
    server = grpc.server(ThreadPoolExecutor(4), options=SERVER_OPTIONS)
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    ch = grpc.insecure_channel(f"127.0.0.1:{port}", options=CLIENT_CHANNEL_OPTIONS)
    call = ch.stream_unary("/bench.Raw/Sink")
    payload = os.urandom(MSG)
    n = total_bytes // MSG
    call(iter([payload] * 4))  # warm-up
    t0 = time.perf_counter()
    call(iter([payload] * n))
    dt = time.perf_counter() - t0
    ch.close()
    server.stop(0)
    return n * MSG / dt / 1e9


def _rss_peak_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def federation_round(params: int, rounds: int, work: Path, num_sites: int = 2) -> dict[str, float]:
    cfg = {
        "name": f"bench-{params}",
        "backend": {"name": "numpy", "shapes": [[params]]},
        "data": {"partitioning": {"num_clients": num_sites}},
        "fl": {"rounds": rounds, "local_steps": 1},
        "transfer": {"chunk_size_bytes": MSG, "compression": "zstd_byte_shuffle"},
        "server": {"done_grace_s": 5, "keep_checkpoints": 1},
    }
    (work / "exp.yaml").write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    ready = work / "ready.json"
    srv_log = open(work / "server.log", "wb")  # noqa: SIM115
    srv = subprocess.Popen(
        [
            str(BIN / "dvla-server"),
            "--config",
            str(work / "exp.yaml"),
            "--listen",
            "127.0.0.1:0",
            "--state-dir",
            str(work / "server"),
            "--ready-file",
            str(ready),
            "--insecure",
        ],
        stdout=srv_log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    addr = wait_ready_file(ready, 60, alive=lambda: srv.poll() is None)["grpc_address"]
    sites = []
    names = [f"site-{i}" for i in range(num_sites)]
    for s in names:
        f = open(work / f"{s}.log", "wb")  # noqa: SIM115
        sites.append(
            subprocess.Popen(
                [
                    sys.executable,
                    str(Path(__file__).parent / "site.py"),
                    "--server",
                    addr,
                    "--site-id",
                    s,
                    "--state-dir",
                    str(work / s),
                ],
                stdout=f,
                stderr=subprocess.STDOUT,
                env=env,
            )
        )
    peak = {"kib": 0}

    def watch() -> None:
        while srv.poll() is None:
            peak["kib"] = max(peak["kib"], _rss_peak_kib(srv.pid))
            time.sleep(0.1)  # sampling a counter, not synchronising

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    for p in sites:
        p.wait(timeout=1800)
    srv.wait(timeout=600)
    t.join()
    rows = [json.loads(x) for x in (work / "server" / "rounds.jsonl").read_text().splitlines()]
    from datetime import datetime

    stamps = {}
    for e in read_json_events(work / "server.log"):
        if e.get("event") in ("round.opened", "checkpoint.written") and e.get("round"):
            stamps[(e["event"], e["round"])] = datetime.fromisoformat(e["timestamp"])
    # A round's cycle: from its opening to the next round's opening (broadcast included).
    cycles = [
        (stamps[("round.opened", r + 1)] - stamps[("round.opened", r)]).total_seconds()
        for r in range(2, rounds)
        if ("round.opened", r + 1) in stamps
    ]
    cycles.append(
        (stamps[("checkpoint.written", rounds)] - stamps[("round.opened", rounds)]).total_seconds()
    )
    evs = [e for s in names for e in read_json_events(work / f"{s}.log")]
    # Round 1 only is steady state for the initial upload; use every round's transfers.
    ups = [e for e in evs if e.get("event") == "upload.done"]
    downs = [e for e in evs if e.get("event") == "download.done"]
    raw_delta = params * 2
    last = rows[1:] or rows
    return {
        "up_gbps": sum(raw_delta / e["seconds"] for e in ups) / len(ups) / 1e9,
        "down_gbps": sum(raw_delta / e["seconds"] for e in downs) / len(downs) / 1e9,
        "wire_ratio_up": sum(r["bytes_up_wire"] for r in rows)
        / sum(r["bytes_up_raw"] for r in rows),
        "wire_ratio_down": sum(r["bytes_down_wire"] for r in rows)
        / max(1, sum(r["bytes_down_raw"] for r in rows)),
        "agg_gparam_s": sum(2 * params / r["aggregation_s"] for r in last) / len(last) / 1e9,
        "broadcast_s": sum(r["broadcast_s"] for r in last) / len(last),
        "round_s": sum(cycles) / len(cycles),
        "peak_rss_mb": peak["kib"] / 1024,
        "master_mb": params * 4 / 2**20,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", nargs="+", type=float, default=[100e6, 400e6])
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    ceiling = raw_grpc_ceiling()
    print(f"raw gRPC ceiling (one stream, 4 MiB byte messages): {ceiling:.2f} GB/s")
    print(
        f"{'params':>8} {'up GB/s':>8} {'down GB/s':>9} {'up %ceil':>8} {'wire/raw up':>11} "
        f"{'down':>6} {'agg Gp/s':>8} {'bcast s':>7} {'round s':>7} {'peak RSS MB':>11} "
        f"{'master MB':>9} {'RSS-master':>10}"
    )
    for n in a.params:
        params = int(n)
        with tempfile.TemporaryDirectory(prefix="dvla-bench-") as d:
            r = federation_round(params, a.rounds, Path(d))
        print(
            f"{params / 1e6:>7.0f}M {r['up_gbps']:>8.2f} {r['down_gbps']:>9.2f} "
            f"{100 * r['up_gbps'] / ceiling:>7.0f}% {r['wire_ratio_up']:>11.3f} "
            f"{r['wire_ratio_down']:>6.3f} {r['agg_gparam_s']:>8.2f} {r['broadcast_s']:>7.2f} "
            f"{r['round_s']:>7.2f} {r['peak_rss_mb']:>11.0f} {r['master_mb']:>9.0f} "
            f"{r['peak_rss_mb'] - r['master_mb']:>10.0f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
