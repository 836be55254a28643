"""Transport benchmark: a real dvla-server and 2 sites on loopback, beside the raw gRPC
ceiling measured in the same run. Prints figures; asserts nothing.

    python bench/transport.py [--params 100e6 400e6] [--rounds 6] [--sites 2 1]
                              [--compression zstd_byte_shuffle none]

Per scope size, in steady state (from round 3 on; rounds 1-2 are printed apart): upload
and download throughput per stream (raw bytes / stream seconds),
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
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path
from typing import Any

import grpc
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dvla.common.config import parse_config
from dvla.common.logs import read_json_events
from dvla.common.supervisor import Child, Supervisor
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, SERVER_OPTIONS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from link import LinkEmulator

MSG = 4 * 1024 * 1024
# Steady state starts at round 3: by then each spool slot that rotates between rounds
# (server uploads, broadcast frames, site deltas) has been written once. Rounds 1-2 pay
# for fresh page-cache pages, about 4 us a page on this VM; they are printed apart.
STEADY_ROUND = 3
BIN = Path(sys.executable).parent


def raw_grpc_ceiling(total_bytes: int = 1 << 30, streams: int = 1) -> float:
    """GB/s of ``streams`` concurrent client-streaming calls of 4 MiB byte messages, no
    protobuf (all streams together)."""
    got = {"n": 0}

    def sink(it, ctx):  # type: ignore[no-untyped-def]
        for m in it:
            got["n"] += len(m)
        return b"ok"

    handler = grpc.method_handlers_generic_handler(
        "bench.Raw", {"Sink": grpc.stream_unary_rpc_method_handler(sink)}
    )
    server = grpc.server(ThreadPoolExecutor(4 + streams), options=SERVER_OPTIONS)
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    chans = [
        grpc.insecure_channel(f"127.0.0.1:{port}", options=CLIENT_CHANNEL_OPTIONS)
        for _ in range(streams)
    ]
    calls = [ch.stream_unary("/bench.Raw/Sink") for ch in chans]
    payload = os.urandom(MSG)
    n = total_bytes // MSG // streams
    for call in calls:
        call(iter([payload] * 4))  # warm-up
    t0 = time.perf_counter()
    with ThreadPoolExecutor(streams) as pool:
        list(pool.map(lambda c: c(iter([payload] * n)), calls))
    dt = time.perf_counter() - t0
    for ch in chans:
        ch.close()
    server.stop(0)
    return streams * n * MSG / dt / 1e9


def _mean(xs: Iterable[float]) -> float:
    got = list(xs)
    return sum(got) / len(got) if got else float("nan")


def _status_kib(pid: int) -> dict[str, int]:
    """VmHWM (the kernel's peak RSS), RssAnon and RssFile of a live process, in KiB."""
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in ("VmHWM", "RssAnon", "RssFile"):
                out[key] = int(rest.split()[0])
    except OSError:
        pass
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class PeakWatch:
    """Peak RSS of each process while it lives: the kernel's VmHWM (anonymous and mapped
    file pages together), and the largest anonymous RSS seen, sampled every 0.1 s (a
    bench site's model is a mapped file: its pages are RssFile, the rest RssAnon)."""

    def __init__(self, procs: dict[str, subprocess.Popen[bytes]]) -> None:
        self.procs = procs
        self.hwm = dict.fromkeys(procs, 0)
        self.anon = dict.fromkeys(procs, 0)
        self.cpu_s = dict.fromkeys(procs, 0.0)  # user + system, last seen
        self.cpu_series: list[tuple[float, dict[str, float]]] = []  # (wall time, cpu_s)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while any(p.poll() is None for p in self.procs.values()):
            for name, p in self.procs.items():
                st = _status_kib(p.pid) if p.poll() is None else {}
                self.hwm[name] = max(self.hwm[name], st.get("VmHWM", 0))
                self.anon[name] = max(self.anon[name], st.get("RssAnon", 0))
                self.cpu_s[name] = max(self.cpu_s[name], _cpu_s(p.pid))
            self.cpu_series.append((time.time(), dict(self.cpu_s)))
            time.sleep(0.1)  # sampling counters, not synchronising

    def join(self) -> None:
        self._t.join()

    def cpu_between(self, t0: float, t1: float) -> dict[str, float]:
        """CPU seconds each process spent between two wall times (sampled every 0.1 s)."""
        at = [c for t, c in self.cpu_series if t0 <= t <= t1]
        if len(at) < 2:
            return dict.fromkeys(self.procs, float("nan"))
        return {k: at[-1][k] - at[0][k] for k in self.procs}


def _pinned(cpus: str | None) -> list[str]:
    """A command prefix that keeps a process on ``cpus`` (``taskset -c``), or none."""
    return ["taskset", "-c", cpus] if cpus else []


def _start_server(
    sup: Supervisor, work: Path, env: dict[str, str], cpus: str | None = None
) -> tuple[Child, str, float]:
    """The server (WORK/server.log), its gRPC address and its start time (the numpy
    scope's initial digest is computed before it is ready: seconds per billion
    parameters)."""
    t0 = time.time()
    srv = sup.spawn(
        "server",
        [*_pinned(cpus), str(BIN / "dvla-server"), "--config", str(work / "exp.yaml"), "--listen",
         "127.0.0.1:0", "--state-dir", str(work / "server"), "--ready-file",
         str(work / "ready.json"), "--insecure"],
        env=env,
        session=False,
        ready_file=work / "ready.json",
    )  # fmt: skip
    addr = srv.wait_ready(900)["grpc_address"]
    return srv, addr, time.time() - t0


def _start_site(
    sup: Supervisor,
    work: Path,
    env: dict[str, str],
    addr: str,
    name: str,
    model: str,
    cpus: str | None = None,
) -> Child:
    """A bench site (bench/site.py), logging to WORK/NAME.log."""
    return sup.spawn(
        name,
        [*_pinned(cpus), sys.executable, str(Path(__file__).parent / "site.py"), "--server", addr,
         "--site-id", name, "--state-dir", str(work / name), "--model", model],
        env=env,
        session=False,
    )  # fmt: skip


def _server_stamps(work: Path) -> dict[tuple[str, int], datetime]:
    """The server's round.opened, round.folded, checkpoint.written and last
    upload.committed per round."""
    stamps: dict[tuple[str, int], datetime] = {}
    for e in read_json_events(work / "server.log"):
        kind = e.get("event")
        if kind in (
            "round.opened",
            "round.folded",
            "checkpoint.written",
            "upload.committed",
        ) and e.get("round"):
            stamps[(kind, e["round"])] = datetime.fromisoformat(e["timestamp"])
    return stamps


def _phases(work: Path, evs: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[str, float]:
    """Where a steady round goes (means from round STEADY_ROUND on): the slowest site's
    download and upload (its delta is cast beside the upload), the last commit to the
    fold (aggregation included), the fold to the next round's opening (its broadcast
    encode) and the checkpoint write, which runs beside the next round."""
    st = _server_stamps(work)

    def site_max(event: str) -> float:
        per: dict[int, float] = {}
        for e in evs:
            if e.get("event") == event and e.get("round", 0) >= STEADY_ROUND:
                per[e["round"]] = max(per.get(e["round"], 0.0), float(e["seconds"]))
        return _mean(per.values())

    def gap(a: str, b: str, shift: int = 0) -> float:
        return _mean(
            (st[(b, r + shift)] - st[(a, r)]).total_seconds()
            for (ev, r) in list(st)
            if ev == a and r >= STEADY_ROUND and (b, r + shift) in st
        )

    return {
        "download_s": site_max("download.done"),
        "upload_s": site_max("upload.done"),
        "cast_s": site_max("delta.spooled"),
        "commit_to_fold_s": gap("upload.committed", "round.folded"),
        "aggregation_s": _mean(r["aggregation_s"] for r in rows if r["round"] >= STEADY_ROUND),
        "fold_to_open_s": gap("round.folded", "round.opened", 1),
        "ckpt_write_s": gap("round.folded", "checkpoint.written"),
    }


def _steady_cpu(work: Path, watch: PeakWatch, names: list[str], rounds: int) -> dict[str, float]:
    """CPU seconds per steady round of the server and of a site (mean): on 2 shared cores
    a round lasts about as long as the CPU work of all its processes together."""
    st = _server_stamps(work)
    first = min(STEADY_ROUND, rounds)
    if ("round.opened", first) not in st or ("checkpoint.written", rounds) not in st:
        return {"server_cpu_s": float("nan"), "site_cpu_s": float("nan")}
    t0 = st[("round.opened", first)].timestamp()
    t1 = st[("checkpoint.written", rounds)].timestamp()
    cpu = watch.cpu_between(t0, t1)
    n = rounds - first + 1
    return {"server_cpu_s": cpu["server"] / n, "site_cpu_s": _mean(cpu[s] for s in names) / n}


def _cycles(work: Path, rounds: int) -> dict[int, float]:
    """Each round's cycle from the server's log: its opening to the next round's opening
    (broadcast included); the last one to its checkpoint."""
    stamps = _server_stamps(work)
    every = {
        r: (stamps[("round.opened", r + 1)] - stamps[("round.opened", r)]).total_seconds()
        for r in range(1, rounds)
        if ("round.opened", r + 1) in stamps and ("round.opened", r) in stamps
    }
    every[rounds] = (
        stamps[("checkpoint.written", rounds)] - stamps[("round.opened", rounds)]
    ).total_seconds()
    return every


def fitting_site_model(params: int, num_sites: int) -> str:
    """The bench site's model: "memory" where every site's float32 model and the server's
    master fit in half the machine's RAM, else "file" (a mapped file). Below
    that line a mapped file only costs writeback of its dirty pages every round (at
    100 M: 2.8 s a round where anonymous memory gave 2.2 s)."""
    need = (num_sites + 1) * 4 * params
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return "memory" if need <= total // 2 else "file"


def federation_round(
    params: int,
    rounds: int,
    work: Path,
    num_sites: int = 2,
    compression: str = "zstd_byte_shuffle",
    site_model: str = "auto",
    pin: bool = False,
    link: tuple[float, float] | None = None,
    upload_window_bytes: int | None = None,
    chunk_size_bytes: int | None = None,
    download_window_bytes: int | None = None,
) -> dict[str, float]:
    """One federation of bench sites. ``site_model``: "auto" (fitting_site_model),
    "memory" or "file". ``pin``: the server on CPU 0 and the sites on the others
    (``taskset``), as when the server has a machine of its own; otherwise all share
    every core. ``link``: each site reaches the server through a link emulator of its
    own (bench/link.py: rate in bit/s, one-way delay in s). ``upload_window_bytes``: the
    experiment's transfer.upload_window_bytes (default: the schema's); likewise
    ``download_window_bytes`` (None: the sites' windows are grown by gRPC's probe), and
    ``chunk_size_bytes`` (None: sized from the sites, common/link_sizing.py)."""
    if site_model == "auto":
        site_model = fitting_site_model(params, num_sites)
    cfg = {
        "name": f"bench-{params}",
        "backend": {"name": "numpy", "shapes": [[params]]},
        "data": {"partitioning": {"num_clients": num_sites}},
        "fl": {"rounds": rounds, "local_steps": 1},
        "transfer": {
            # None: left unset (the experiment's default), as a user who sets nothing.
            **({"chunk_size_bytes": chunk_size_bytes} if chunk_size_bytes else {}),
            "compression": compression,
            **({"upload_window_bytes": upload_window_bytes} if upload_window_bytes else {}),
            **({"download_window_bytes": download_window_bytes} if download_window_bytes else {}),
        },
        "server": {"done_grace_s": 5, "keep_checkpoints": 1},
    }
    (work / "exp.yaml").write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    ncpu = os.cpu_count() or 1
    server_cpus = "0" if pin and ncpu > 1 else None
    site_cpus = f"1-{ncpu - 1}" if server_cpus else None
    # Every process it started is stopped on the way out, however the case ends.
    sup = Supervisor(work, append=False, grace_s=10)
    links: list[LinkEmulator] = []
    try:
        srv, addr, server_start_s = _start_server(sup, work, env, server_cpus)
        t_sites = time.time()
        names = [f"site-{i}" for i in range(num_sites)]
        links = [LinkEmulator(addr, *link).start() for _ in names] if link else []
        dials = [lk.address for lk in links] or [addr] * num_sites
        sites = [
            _start_site(sup, work, env, dial, s, site_model, site_cpus)
            for s, dial in zip(names, dials, strict=True)
        ]
        watch = PeakWatch({c.name: c.popen for c in (srv, *sites)})
        for c in sites:
            c.wait(timeout=3600)
        srv.wait(timeout=600)
        watch.join()
    finally:
        for lk in links:
            lk.stop()
        sup.stop()
    rows = [json.loads(x) for x in (work / "server" / "rounds.jsonl").read_text().splitlines()]
    every = _cycles(work, rounds)
    evs = [e for s in names for e in read_json_events(work / f"{s}.log")]
    # A site's start: launch to registered (it digests its initial weights first).
    registered = [
        datetime.fromisoformat(e["timestamp"]).timestamp() - t_sites
        for e in evs
        if e.get("event") == "site.registered"
    ]
    return {
        **_transfer_figures(evs, rows, params, num_sites),
        **_phases(work, evs, rows),
        "round_s": _mean(c for r, c in every.items() if r >= min(STEADY_ROUND, rounds)),
        "round_all_s": _mean(every.values()),
        "peak_rss_mb": watch.hwm["server"] / 1024,
        "master_mb": params * 4 / 2**20,
        "site_rss_mb": max(watch.hwm[s] for s in names) / 1024,
        "site_anon_mb": max(watch.anon[s] for s in names) / 1024,
        "server_start_s": server_start_s,
        "site_start_s": min(registered) if registered else float("nan"),
        "delta_spool_s": _mean(e["seconds"] for e in evs if e.get("event") == "delta.spooled"),
        "chunk_size_bytes": parse_config(cfg).transfer.chunk_size_bytes,  # as sized
        **_steady_cpu(work, watch, names, rounds),
    }


def _transfer_figures(
    evs: list[dict[str, Any]], rows: list[dict[str, Any]], params: int, num_sites: int
) -> dict[str, float]:
    raw_delta = params * 2

    def gbps(event: str, steady: bool) -> float:
        return _mean(
            raw_delta / e["seconds"] / 1e9
            for e in evs
            if e.get("event") == event and (e["round"] >= STEADY_ROUND) == steady
        )

    last = rows[1:] or rows
    return {
        "up_gbps": gbps("upload.done", True),
        "down_gbps": gbps("download.done", True),
        "up_cold_gbps": gbps("upload.done", False),
        "down_cold_gbps": gbps("download.done", False),
        "wire_ratio_up": sum(r["bytes_up_wire"] for r in rows)
        / sum(r["bytes_up_raw"] for r in rows),
        "wire_ratio_down": sum(r["bytes_down_wire"] for r in rows)
        / max(1, sum(r["bytes_down_raw"] for r in rows)),
        "agg_gparam_s": _mean(num_sites * params / r["aggregation_s"] / 1e9 for r in last),
        "broadcast_s": _mean(r["broadcast_s"] for r in last),
        "wire_bytes_round": _mean(r["bytes_up_wire"] + r["bytes_down_wire"] for r in rows),
        # Each direction apart (all sites together): what bench/grpc_ceiling.py moves.
        "wire_down_round": _mean(r["bytes_down_wire"] for r in rows),
        "wire_up_round": _mean(r["bytes_up_wire"] for r in rows),
    }


def _print_row(
    r: dict[str, float], params: int, sites: int, comp: str, ceiling: float, ceiling_k: float
) -> None:
    """One case's figures: the table row, its cold rounds, its sites and start."""
    print(
        f"{params / 1e6:>6.0f}M {sites:>5} {comp:>17} {r['up_gbps']:>7.2f} "
        f"{100 * r['up_gbps'] / ceiling:>4.0f}% {sites * r['up_gbps']:>6.2f} "
        f"{100 * sites * r['up_gbps'] / ceiling_k:>4.0f}% "
        f"{r['down_gbps']:>7.2f} {100 * r['down_gbps'] / ceiling:>4.0f}% "
        f"{sites * r['down_gbps']:>6.2f} "
        f"{100 * sites * r['down_gbps'] / ceiling_k:>4.0f}% "
        f"{r['wire_ratio_up']:>8.3f} "
        f"{r['agg_gparam_s']:>8.2f} {r['round_s']:>7.2f} {r['peak_rss_mb']:>7.0f} "
        f"{r['master_mb']:>6.0f} {r['peak_rss_mb'] - r['master_mb']:>7.0f}",
        flush=True,
    )
    print(
        f"{'':>31} rounds 1-2 (cold page cache): up/strm {r['up_cold_gbps']:.2f} "
        f"{100 * r['up_cold_gbps'] / ceiling:.0f}%, dn/strm "
        f"{r['down_cold_gbps']:.2f} {100 * r['down_cold_gbps'] / ceiling:.0f}%",
        flush=True,
    )
    # A bench site's own tensors are its float32 model (a mapped file).
    print(
        f"{'':>31} site peak RSS {r['site_rss_mb']:.0f} MB (model "
        f"{r['master_mb']:.0f} MB, over it {r['site_rss_mb'] - r['master_mb']:.0f}; "
        f"anonymous {r['site_anon_mb']:.0f}); start: server "
        f"{r['server_start_s']:.1f} s, sites {r['site_start_s']:.1f} s more; "
        f"delta cast+spool {r['delta_spool_s']:.2f} s; all rounds "
        f"{r['round_all_s']:.2f} s/round",
        flush=True,
    )
    print(
        f"{'':>31} a steady round: download {r['download_s']:.2f} s, upload "
        f"{r['upload_s']:.2f} s (delta cast beside it {r['cast_s']:.2f} s), last commit to "
        f"fold {r['commit_to_fold_s']:.2f} s (aggregation {r['aggregation_s']:.2f} s), "
        f"fold to next round {r['fold_to_open_s']:.2f} s (slowest site each), checkpoint "
        f"write beside the next round {r['ckpt_write_s']:.2f} s; "
        f"CPU s per steady round: server {r['server_cpu_s']:.2f}, each site "
        f"{r['site_cpu_s']:.2f}",
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", nargs="+", type=float, default=[100e6, 400e6])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--sites", nargs="+", type=int, default=[2])
    ap.add_argument("--compression", nargs="+", default=["zstd_byte_shuffle"])
    ap.add_argument(
        "--site-model",
        choices=["auto", "file", "memory"],
        default="auto",
        help="a bench site's model: a mapped file in its state dir, or anonymous memory "
        "(auto: memory where all models fit in half the RAM)",
    )
    ap.add_argument(
        "--pin",
        action="store_true",
        help="the server on CPU 0, the sites on the other cores (as on machines of their own)",
    )
    ap.add_argument(
        "--keep",
        type=Path,
        help="keep each run's state and logs under this directory (default: a temp dir)",
    )
    a = ap.parse_args()
    ceiling = raw_grpc_ceiling()
    ceilings = {k: raw_grpc_ceiling(streams=k) for k in sorted(set(a.sites)) if k > 1}
    ceilings[1] = ceiling
    print(f"raw gRPC ceiling (4 MiB byte messages, no protobuf): one stream {ceiling:.2f} GB/s")
    for k, c in sorted(ceilings.items()):
        if k > 1:
            print(f"  {k} concurrent streams: {c:.2f} GB/s together")
    print(
        "per stream: raw bytes / that stream's seconds (%ceil: of one raw stream); all: the "
        "sum over the sites' concurrent streams (%ceil: of as many raw streams together); "
        f"transfers and round time from round {STEADY_ROUND} on (steady state)"
    )
    print(
        f"{'params':>7} {'sites':>5} {'codec':>17} {'up/strm':>7} {'%ceil':>5} {'up all':>6} "
        f"{'%ceil':>5} {'dn/strm':>7} {'%ceil':>5} {'dn all':>6} {'%ceil':>5} {'wire/raw':>8} "
        f"{'agg Gp/s':>8} "
        f"{'round s':>7} {'RSS MB':>7} {'master':>6} {'RSS-mst':>7}"
    )
    for n in a.params:
        for sites in a.sites:
            for comp in a.compression:
                params = int(n)
                if a.keep is not None:
                    d = a.keep / f"{params}-{sites}-{comp}"
                    d.mkdir(parents=True, exist_ok=False)
                    r = federation_round(params, a.rounds, d, sites, comp, a.site_model, a.pin)
                else:
                    with tempfile.TemporaryDirectory(prefix="dvla-bench-") as t:
                        r = federation_round(
                            params, a.rounds, Path(t), sites, comp, a.site_model, a.pin
                        )
                _print_row(r, params, sites, comp, ceiling, ceilings[sites])
    return 0


if __name__ == "__main__":
    sys.exit(main())
