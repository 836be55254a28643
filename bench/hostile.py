"""Hostile peers: what they cost the server and the honest sites (issue 13).

    python bench/hostile.py [--params 10000000] [--rounds 5] [--connections 100] [--pairs 2]

Part 1 runs the same two-site federation (real dvla-server, two dvla-client processes,
numpy backend) twice in this process's session: clean, then with hostile connections held
open for the whole run (40 % idle Upload streams, 40 % half-open TCP, 20 % dribbled HTTP/2
prefaces; tests/faults/hostile_load.py). It prints the honest rounds' mean time in each
run and their ratio (target <= 1.5x), and the server's peak RSS and CPU seconds.

Part 2 sends each class of hostile input of issue 13 at its largest size, many times, to
a fresh server and prints the server's RSS and CPU before and after: what one more such
request costs. Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from dvla.common.state_layout import StateLayout

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.faults.hostile_load import HostileLoad  # noqa: E402
from tests.procs import Proc, start_client, start_server  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _config(work: Path, params: int, rounds: int) -> Path:
    cfg = {
        "name": "hostile-bench",
        "backend": {"name": "numpy", "shapes": [[params]], "seed": 0},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": rounds, "local_steps": 1},
        "server": {"done_grace_s": 5, "stream_first_message_s": 5.0},
    }
    p = work / "exp.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


class Sampler:
    """Peak RSS and CPU seconds of one process, sampled until stopped."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak_kib, self.cpu_s = pid, 0, 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            try:
                self.peak_kib = max(self.peak_kib, _rss_kib(self.pid))
                self.cpu_s = _cpu_s(self.pid)
            except (OSError, ValueError, IndexError):
                return  # the process ended

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def federate(work: Path, params: int, rounds: int, hostile: int) -> dict[str, float]:
    work.mkdir(parents=True)
    config = _config(work, params, rounds)
    server = start_server(config, work / "server", work, timeout_s=300)
    sampler = Sampler(server.popen.pid)
    load = None
    if hostile:
        n = hostile
        load = HostileLoad(server.ready["grpc_address"], n * 2 // 5, n * 2 // 5, n - 4 * n // 5)
        load.start()
    sites: list[Proc] = []
    try:
        sites = [start_client(server.ready["grpc_address"], s, work / s, work) for s in ("a", "b")]
        for p in [*sites, server]:
            p.wait(timeout=1800)
    finally:
        if load is not None:
            load.stop()
        sampler.stop()
        for p in [*sites, server]:
            p.kill()
    rows = [
        json.loads(x) for x in StateLayout(work / "server").rounds_jsonl.read_text().splitlines()
    ]
    times = [r["duration_s"] for r in rows]
    return {
        "round_s": sum(times) / len(times),
        "rss_mib": sampler.peak_kib / 1024,
        "cpu_s": sampler.cpu_s,
        "cut": sum(load.cut.values()) if load else 0,
    }


def _mean(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: sum(r[k] for r in runs) / len(runs) for k in runs[0]}


def part1(args: argparse.Namespace, tmp: Path) -> None:
    # Alternated, so a busy spell of the machine falls on both kinds of run.
    cleans, hostiles = [], []
    for i in range(args.pairs):
        cleans.append(federate(tmp / f"clean{i}", args.params, args.rounds, 0))
        hostiles.append(federate(tmp / f"hostile{i}", args.params, args.rounds, args.connections))
    clean, hostile = _mean(cleans), _mean(hostiles)
    print(
        f"\n{args.params / 1e6:.0f} M params, 2 sites, {args.rounds} rounds, "
        f"mean of {args.pairs} runs each"
    )
    print("| run | mean round (s) | server peak RSS (MiB) | server CPU (s) | cut off |")
    print("|---|---|---|---|---|")
    for name, r in (("clean", clean), (f"{args.connections} hostile connections", hostile)):
        print(
            f"| {name} | {r['round_s']:.2f} | {r['rss_mib']:.0f} | {r['cpu_s']:.1f} | "
            f"{r['cut']:.0f} |"
        )
    print(f"honest round time under load: {hostile['round_s'] / clean['round_s']:.2f}x clean")


def part2(tmp: Path, repeat: int) -> None:
    """Each input class at its largest, ``repeat`` times, against one idle server."""
    import grpc

    from dvla.common.chunkwire import federation_stub
    from dvla.v1 import federation_pb2 as pb

    work = tmp / "classes"
    work.mkdir()
    config = _config(work, 1_000_000, 1)
    server = start_server(config, work / "server", work)
    pid = server.popen.pid
    stub = federation_stub(grpc.insecure_channel(server.ready["grpc_address"]))
    big_manifest = [pb.TensorSpec(name=f"t{i:06d}", shape=[1], dtype=1) for i in range(200_000)]
    classes = {
        "chunk claiming 4 GiB (20-byte message)": lambda: stub.Upload(
            iter(
                [
                    pb.UploadRequest(open=pb.UploadOpen(site_id="x", session_token="t")),
                    pb.UploadRequest(chunk=pb.Chunk(raw_length_bytes=2**32 - 1, frame=b"\0")),
                ]
            ),
            timeout=10,
        ),
        "manifest of 200,000 tensors": lambda: stub.Register(
            pb.RegisterRequest(site_id="x", manifest=big_manifest), timeout=30
        ),
        "tensor of shape [1e6, 1e6]": lambda: stub.Register(
            pb.RegisterRequest(
                site_id="x", manifest=[pb.TensorSpec(name="w", shape=[10**6] * 2, dtype=1)]
            ),
            timeout=10,
        ),
        "site id of 100 kB": lambda: stub.Register(
            pb.RegisterRequest(site_id="x" * 100_000), timeout=10
        ),
    }
    print(f"\ninput classes, each sent {repeat} times to one server")
    print("| input | server RSS before -> after (MiB) | server CPU per request (ms) |")
    print("|---|---|---|")
    try:
        for name, send in classes.items():
            rss0, cpu0 = _rss_kib(pid), _cpu_s(pid)
            n = repeat if "200,000" not in name else max(1, repeat // 10)
            for _ in range(n):
                with contextlib.suppress(grpc.RpcError):  # refused, as it must be
                    send()
            rss1, cpu1 = _rss_kib(pid), _cpu_s(pid)
            print(
                f"| {name} (x{n}) | {rss0 / 1024:.0f} -> {rss1 / 1024:.0f} | "
                f"{(cpu1 - cpu0) / n * 1000:.2f} |"
            )
    finally:
        server.kill()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", type=int, default=10_000_000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--connections", type=int, default=100)
    p.add_argument("--repeat", type=int, default=200)
    p.add_argument("--pairs", type=int, default=2, help="clean/hostile runs, alternated")
    args = p.parse_args()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="dvla-hostile-") as d:
        part1(args, Path(d))
        part2(Path(d), args.repeat)
    print(f"\n(bench took {time.monotonic() - t0:.0f} s)")


if __name__ == "__main__":
    main()
