"""The site daemon's scope path at any size, without a server (issue 15 item 2, where a
whole federation does not fit on this machine): the bench backend's memory-mapped model,
the initial digest, a bf16 global written chunk by chunk into the backend through the
download spool (as GlobalDownload does), the delta cast and spooled, and the upload's
chunk reads and encoding, apart and then overlapped as the daemon runs them. Prints each
phase's seconds and the process's peak RSS against the backend's own tensors; asserts
nothing.

    python bench/site_stream.py [--params 3.35e9] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dvla.client.scope_stream import ScopeStream
from dvla.client.spool import DownloadSpool, Spool
from dvla.common.codec import ChunkEncoder, ordered_map
from dvla.common.config import NumpyBackendConfig, TransferConfig
from dvla.common.memory import tune_malloc
from dvla.common.streams import scope_format

CHUNK = 4 * 1024 * 1024


def _bench_backend() -> type:
    """bench/site.py's InstantBackend ("site" is the standard library's module name)."""
    spec = importlib.util.spec_from_file_location(
        "dvla_bench_site", Path(__file__).with_name("site.py")
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.InstantBackend  # type: ignore[no-any-return]


def _status() -> dict[str, int]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmHWM", "RssAnon"):
            out[key] = int(rest.split()[0]) * 1024
    return out


class AnonPeak(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak = 0
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.05):
            self.peak = max(self.peak, _status()["RssAnon"])


def phases(params: int, work: Path) -> list[tuple[str, float]]:
    cfg = NumpyBackendConfig(name="numpy", shapes=[[params]])
    out: list[tuple[str, float]] = []
    t = time.perf_counter()
    backend = _bench_backend()(cfg, "site-0", work / "site")
    out.append(("model drawn into its mapped file", time.perf_counter() - t))
    stream = ScopeStream(backend.manifest(), backend, CHUNK)
    t = time.perf_counter()
    stream.f32_digest(threads=2)
    out.append(("initial digest", time.perf_counter() - t))
    transfer = TransferConfig(chunk_size_bytes=CHUNK, compression="zstd_byte_shuffle")
    fmt = scope_format(transfer, backend.manifest(), "broadcast")
    spool = DownloadSpool(work / "site" / "download", 1, b"\0" * 32)
    spool.open(fmt, 0)
    chunk = np.arange(CHUNK // 2, dtype=np.uint16)  # some bf16 bits
    t = time.perf_counter()
    for seq in range(fmt.num_chunks):
        off, length = fmt.chunk_span(seq)
        raw = memoryview(chunk).cast("B")[:length]
        stream.write_global(off, raw)
        spool.append(off, raw, 0)
    spool.close()
    backend.scope_received()
    out.append(("global written into the model (+ download spool)", time.perf_counter() - t))
    t = time.perf_counter()
    sp = Spool(work / "site", CHUNK).put(
        1, fmt, stream.delta_chunk, global_sha256="", num_samples=1, num_episodes=0, metrics={}
    )
    out.append(("delta cast and spooled", time.perf_counter() - t))
    enc = ChunkEncoder(fmt, None)
    t = time.perf_counter()
    for _ in ordered_map(
        lambda q: enc.encode(q, memoryview(sp.read_chunk(fmt, q))), range(fmt.num_chunks), 2
    ):
        pass
    out.append(("upload chunks read and encoded", time.perf_counter() - t))
    # The daemon's path since the upload overlaps the cast: the two phases above at once.
    t = time.perf_counter()
    w = Spool(work / "site", CHUNK).start(
        2, fmt, stream.delta_chunk, global_sha256="", num_samples=1, num_episodes=0, metrics={}
    )
    for _ in ordered_map(
        lambda q: enc.encode(q, memoryview(w.read_chunk(fmt, q))), range(fmt.num_chunks), 2
    ):
        pass
    w.wait()
    out.append(("delta cast, spooled and encoded as one pass", time.perf_counter() - t))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", type=float, default=3.35e9)
    ap.add_argument("--dir", default=None, help="where the site's state dir goes")
    a = ap.parse_args()
    tune_malloc()
    watch = AnonPeak()
    watch.start()
    with tempfile.TemporaryDirectory(prefix="dvla-site-stream-", dir=a.dir) as d:
        got = phases(int(a.params), Path(d))
    watch.done.set()
    model = int(a.params) * 4
    hwm = _status()["VmHWM"]
    print(f"scope {a.params / 1e9:.2f} B params; the model {model / 1e9:.2f} GB (a mapped file)")
    for name, s in got:
        print(f"  {name:<50} {s:7.1f} s")
    print(
        f"peak RSS {hwm / 1e9:.2f} GB = model + {(hwm - model) / 1e9:.2f} GB; "
        f"peak anonymous RSS {watch.peak / 1e9:.2f} GB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
