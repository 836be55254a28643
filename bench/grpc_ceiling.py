"""This machine's ceiling for a round's wire bytes (issue 30 item 3): raw gRPC streams
moving as many bytes, in chunks of the same size, between the same kind of processes.

One server process and SITES client processes, on loopback, with dvla's own channel and
server options (common/wire.py). Each client, at a common go signal, downloads its share
of the broadcast (a server-streaming call, as dvla's Download) and then uploads its reply
(a client-streaming call, as dvla's Upload); the clients run concurrently, as the sites
do. The messages are raw bytes with identity serializers: no protobuf, no codec, no
checksum, no disk; the sender reuses one payload, the receiver only counts. The ceiling is
the span from the go signal to the last client's last byte acknowledged, so it includes
what a round cannot avoid (each call's set-up and the ack of its last message) and
nothing else. Used by bench/peer_flower.py; runnable on its own:

    python bench/grpc_ceiling.py --down-bytes 134e6 --up-bytes 134e6 --chunk-bytes 2.8e6
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import grpc

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, SERVER_OPTIONS

SERVICE = "bench.Ceiling"
_u64 = 8  # a request: (bytes wanted, chunk bytes), 8 bytes each, little-endian


def _payload(n: int) -> bytes:
    # Incompressible and shared: the sender builds one and sends it again and again.
    return os.urandom(n)


def serve(ready_file: Path) -> int:
    """The server: Down streams the bytes asked for; Up counts what comes in."""
    payloads: dict[int, bytes] = {}

    def down(req: bytes, ctx: Any) -> Any:
        total = int.from_bytes(req[:_u64], "little")
        chunk = int.from_bytes(req[_u64:], "little")
        p = payloads.setdefault(chunk, _payload(chunk))
        while total > 0:
            yield p if total >= chunk else p[:total]
            total -= chunk

    def up(it: Any, ctx: Any) -> bytes:
        n = sum(len(m) for m in it)
        return n.to_bytes(_u64, "little")

    handler = grpc.method_handlers_generic_handler(
        SERVICE,
        {
            "Down": grpc.unary_stream_rpc_method_handler(down),
            "Up": grpc.stream_unary_rpc_method_handler(up),
        },
    )
    server = grpc.server(ThreadPoolExecutor(8), options=SERVER_OPTIONS)
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    tmp = ready_file.with_suffix(".tmp")
    tmp.write_text(json.dumps({"port": port, "pid": os.getpid()}))
    os.replace(tmp, ready_file)
    sys.stdin.read()  # until the parent closes our stdin
    server.stop(0)
    return 0


def _one_round(ch: grpc.Channel, down_bytes: int, up_bytes: int, chunk: int) -> None:
    down = ch.unary_stream(f"/{SERVICE}/Down")
    up = ch.stream_unary(f"/{SERVICE}/Up")
    req = down_bytes.to_bytes(_u64, "little") + chunk.to_bytes(_u64, "little")
    got = sum(len(m) for m in down(req))
    if got != down_bytes:
        raise RuntimeError(f"downloaded {got} bytes of {down_bytes}")
    p = _payload(chunk)
    n_full, rest = divmod(up_bytes, chunk)
    msgs = [p] * n_full + ([p[:rest]] if rest else [])
    acked = int.from_bytes(up(iter(msgs)), "little")
    if acked != up_bytes:
        raise RuntimeError(f"uploaded {acked} bytes of {up_bytes}")


def client(port: int, down_bytes: int, up_bytes: int, chunk: int) -> int:
    """A client: warm the channel, then one round per line on stdin ("go"), each
    answered with a JSON line of its wall-clock start and end."""
    ch = grpc.insecure_channel(f"127.0.0.1:{port}", options=CLIENT_CHANNEL_OPTIONS)
    # Warm-up: the connection, gRPC's flow-control windows and both handlers.
    _one_round(ch, 4 * chunk, 4 * chunk, chunk)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            break
        t0 = time.time()
        _one_round(ch, down_bytes, up_bytes, chunk)
        print(json.dumps({"start": t0, "end": time.time()}), flush=True)
    ch.close()
    return 0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ceiling_round(
    down_bytes: int, up_bytes: int, chunk_bytes: int, sites: int = 2, repeats: int = 3
) -> dict[str, Any]:
    """Seconds raw gRPC takes to move a round's wire bytes: each of ``sites`` clients
    downloads ``down_bytes`` and uploads ``up_bytes`` in ``chunk_bytes`` messages.
    ``seconds``: the median of ``repeats`` rounds (``all_s``: each one); ``cpu_s``: the
    CPU seconds of all the processes per round (their warm-up left out)."""
    me = [sys.executable, str(Path(__file__).resolve())]
    ready = Path(os.environ.get("TMPDIR", "/tmp")) / f"dvla-ceiling-{os.getpid()}.json"
    ready.unlink(missing_ok=True)
    srv = subprocess.Popen([*me, "--serve", str(ready)], stdin=subprocess.PIPE, text=True)
    procs: list[subprocess.Popen[str]] = [srv]
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            if srv.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the raw gRPC ceiling's server did not start")
            time.sleep(0.05)  # polling a ready file another process writes
        port = json.loads(ready.read_text())["port"]
        args = ["--port", str(port), "--down-bytes", str(down_bytes)]
        args += ["--up-bytes", str(up_bytes), "--chunk-bytes", str(chunk_bytes)]
        clients = [
            subprocess.Popen([*me, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            for _ in range(sites)
        ]
        procs += clients
        for c in clients:
            assert c.stdout is not None and c.stdin is not None
            json.loads(c.stdout.readline())  # ready: warmed up
        cpu0 = sum(_cpu_s(p.pid) for p in procs)
        spans = []
        for _ in range(repeats):
            for c in clients:
                c.stdin.write("go\n")  # type: ignore[union-attr]
                c.stdin.flush()  # type: ignore[union-attr]
            got = [json.loads(c.stdout.readline()) for c in clients]  # type: ignore[union-attr]
            spans.append(max(g["end"] for g in got) - min(g["start"] for g in got))
        cpu = (sum(_cpu_s(p.pid) for p in procs) - cpu0) / repeats
    finally:
        for p in procs:
            if p.stdin is not None:
                p.stdin.close()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        ready.unlink(missing_ok=True)
    total = sites * (down_bytes + up_bytes)
    med = sorted(spans)[len(spans) // 2]
    return {
        "seconds": med,
        "all_s": spans,
        "cpu_s": cpu,
        "wire_bytes": total,
        "gbps": total / med / 1e9,
        "chunk_bytes": chunk_bytes,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--serve", type=Path, help=argparse.SUPPRESS)  # the server process
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)  # a client process
    ap.add_argument("--down-bytes", type=float, default=134e6, help="per site")
    ap.add_argument("--up-bytes", type=float, default=134e6, help="per site")
    ap.add_argument("--chunk-bytes", type=float, default=2.8e6)
    ap.add_argument("--sites", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    down, up, chunk = int(a.down_bytes), int(a.up_bytes), int(a.chunk_bytes)
    if a.serve is not None:
        return serve(a.serve)
    if a.port is not None:
        return client(a.port, down, up, chunk)
    r = ceiling_round(down, up, chunk, a.sites, a.repeats)
    print(
        f"raw gRPC, {a.sites} clients x ({down / 1e6:.0f} MB down + {up / 1e6:.0f} MB up) in "
        f"{chunk / 1e6:.2f} MB messages: {r['seconds']:.3f} s (median of "
        f"{', '.join(f'{s:.3f}' for s in r['all_s'])}), {r['gbps']:.2f} GB/s, "
        f"{r['cpu_s']:.2f} CPU-s per round, load {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
