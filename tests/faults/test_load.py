"""Load: 32 sites on one real dvla-server, several rounds, and reconnect storms (all 32
drop their connection and re-register at once, several times). 32 dvla-client processes
are too heavy for this machine, so 32 protocol sessions run from threads of this process
(the wire site); the server is the real process and its memory is read from /proc."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies.fedavg import FedAvg
from dvla.v1 import federation_pb2 as pb
from tests.faults import harness as h
from tests.faults.wire import Experiment, WireSite

pytestmark = pytest.mark.loopback
SITES = 32
ROUNDS = 5
STORMS_PER_GAP = 3  # storms between consecutive rounds: 12 in all
RSS_GROWTH_LIMIT_KIB = 8 * 1024


def _delta(i: int, r: int, numel: int) -> np.ndarray:
    return f32_to_bf16_bits(np.full(numel, 0.001 * (i + 1) * (-1) ** r, np.float32))


def test_32_sites_and_reconnect_storms(tmp_path: Path, procs: list, fault_report) -> None:
    row = fault_report.row(
        f"{SITES} sites at once + {STORMS_PER_GAP * (ROUNDS - 1)} reconnect storms"
    )
    cfg = h.config(tmp_path, ROUNDS, num_clients=SITES, shapes=[[128, 64], [64]], chunk=4096)
    lab = h.Lab(tmp_path, procs, cfg)
    server = lab.start_server()
    pid = server.popen.pid
    x = Experiment(cfg)
    barrier = threading.Barrier(SITES + 1, timeout=120)
    errors: list[str] = []
    storms_done: list[int] = []
    rss_after_storm: list[int] = []
    threads_after_storm: list[int] = []
    samples: list[int] = []
    stop = threading.Event()

    def sampler() -> None:
        while not stop.wait(0.02):
            samples.append(h.rss_kib(pid))

    def site(i: int) -> None:
        w = WireSite(lab.address, f"load-{i:02d}", x)
        try:
            barrier.wait()  # all 32 register at once
            if w.register().upload_initial:
                assert w.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
                assert w.upload_initial().committed
            for r in range(1, ROUNDS + 1):
                for _ in range(10):  # bounded: long polls of 30 s
                    plan = w.wait(after=r - 1, max_wait=30)
                    if plan.action == pb.ROUND_ACTION_TRAIN:
                        break
                assert plan.action == pb.ROUND_ACTION_TRAIN and plan.plan.round == r, plan
                assert w.download(r).size == x.numel
                resp = w.upload(
                    w.messages(
                        _delta(i, r, x.numel).tobytes(),
                        round=r,
                        kind=pb.PAYLOAD_KIND_DELTA,
                        itemsize=2,
                    )
                )
                assert resp.committed and not resp.duplicate
                if r < ROUNDS:
                    for _ in range(STORMS_PER_GAP):
                        barrier.wait()
                        w.reconnect()  # a new TCP connection and a new session, all at once
                        w.register()
                        barrier.wait()
            assert w.wait(after=ROUNDS, max_wait=30).action == pb.ROUND_ACTION_DONE
        except Exception as err:  # reported below, with the site
            errors.append(f"load-{i:02d}: {type(err).__name__}: {err}")
            barrier.abort()
        finally:
            w.close()

    threads = [threading.Thread(target=site, args=(i,), daemon=True) for i in range(SITES)]
    rss_idle = h.rss_kib(pid)
    t0 = time.monotonic()
    try:
        mon = threading.Thread(target=sampler, daemon=True)
        mon.start()
        for t in threads:
            t.start()
        barrier.wait()
        for _ in range((ROUNDS - 1) * STORMS_PER_GAP):
            barrier.wait()  # storm starts
            barrier.wait()  # every site re-registered
            storms_done.append(1)
            rss_after_storm.append(h.rss_kib(pid))
            threads_after_storm.append(h.proc_status(pid, "Threads"))
        for t in threads:
            t.join(timeout=120)
        stop.set()
        mon.join(timeout=10)
        assert not errors, errors[:5]
        h.finish([server])
    except threading.BrokenBarrierError:
        stop.set()
        raise AssertionError(f"a site failed: {errors[:5]}") from None
    elapsed = time.monotonic() - t0
    row.injected = len(storms_done)

    m = h.prom(lab.state / "metrics.prom")
    assert not [k for k, v in m.items() if k.startswith("dvla_server_updates_rejected") and v]
    rows = h.round_rows(lab.state)
    assert [r["num_sites"] for r in rows] == [SITES] * ROUNDS
    # The master is what the server's own aggregation makes of these deltas, in-process.
    master = x.initial.copy()
    files = tmp_path / "ref"
    files.mkdir()
    for r in range(1, ROUNDS + 1):
        ups = []
        for i in range(SITES):
            p = files / f"{i}.{r}.bin"
            _delta(i, r, x.numel).tofile(p)
            ups.append(SpooledUpdate(f"load-{i:02d}", p, 10.0))
        aggregate(master, ups, FedAvg(), {}, r)
    assert h.bit_equal(master, h.read_master(lab.state, ROUNDS, cfg))
    growth = rss_after_storm[-1] - rss_after_storm[0]
    gaps = [
        rss_after_storm[g : g + STORMS_PER_GAP]
        for g in range(0, len(rss_after_storm), STORMS_PER_GAP)
    ]
    in_gap = max(g[-1] - g[0] for g in gaps)  # storms alone, no round between them
    peak = max(samples)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.bytes_resent = "-"
    row.equal_clean = "n/a; in-process: yes"
    assert row.rounds_lost == 0
    # What growth there is follows gRPC's worker pool filling up to its bound (threads,
    # reported below), not the storms: storms with no round between them add nothing.
    assert growth <= RSS_GROWTH_LIMIT_KIB, rss_after_storm
    assert in_gap <= 2 * 1024, rss_after_storm
    fault_report.figure(
        f"32-site load: server RSS {rss_idle / 1024:.0f} MiB idle, peak {peak / 1024:.0f} MiB "
        f"under load; after each of {len(rss_after_storm)} storms "
        f"{[round(v / 1024, 1) for v in rss_after_storm]} MiB (growth first->last "
        f"{growth / 1024:+.1f} MiB, at most {in_gap / 1024:+.1f} MiB over the "
        f"{STORMS_PER_GAP} storms between two rounds; server threads "
        f"{threads_after_storm[0]}->{threads_after_storm[-1]}); {ROUNDS} rounds x {SITES} "
        f"sites in {elapsed:.1f} s"
    )
    row.survived = True
