"""Privacy's cost per round: secure aggregation and central DP against plain FedAvg.

    python bench/privacy.py [--params 10e6 100e6] [--sites 2 8] [--repeats 3] [--out FILE]

Everything runs in this one process, one thread, on real code paths:

- site: plain is the bf16 delta chunks (ScopeStream.delta_chunk) through the upload's
  ChunkEncoder (xxh3, byte planes, zstd; the stream format of common/streams.py);
  secagg is MaskedRound.chunk (bf16 round trip, fixed point, self mask + K-1 pairwise
  ChaCha20 masks) through the masked stream's ChunkEncoder (codec_format: zstd, no
  planes), plus dealt() (Shamir shares, AES-GCM, commitments). With central DP the
  secagg site also clips its delta (client/privacy.py SiteStage: a norm pass, a scale).
- bytes: the upload's wire bytes (zstd frames) and, masked, the SecAggDealt message.
- server: ``aggregate`` of K raw bf16 spools vs ``fold_masked`` of K masked spools
  (unmasking with K self seeds; then K-1 inputs and K-1 corrections, one site dropped),
  each also under DPStrategy (server/privacy.py: the server clips without secagg, and
  noises the mean). Spools are files of a temporary directory, in the page cache as
  the server has them just after spooling. Peak RSS: psutil sampled every 5 ms.
- unmasking: the sites' answers and the server's checks and reconstruction
  (SiteSecAgg.answer, Unmasking.accept/result), which do not depend on the scope.

Sites run in parallel in a round, so the round estimate takes one site's cost, plus its
upload at a stated link rate (bytes / rate, no RTT), plus the unmasking and the fold.
Medians of --repeats (site secagg: of the K sites' passes). Prints figures; checks only
that the masked fold is the plain one within the fixed point's step and that the
unmasking reconstructs the sites' self-mask seeds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from dvla.client.privacy import SiteStage, delta_pieces
from dvla.client.scope_stream import ScopeStream
from dvla.client.secagg import MaskedRound, SiteSecAgg
from dvla.common import secagg as sa
from dvla.common.codec import ChunkEncoder
from dvla.common.config import PrivacyConfig, TransferConfig
from dvla.common.masked_codec import MASKED
from dvla.common.memory import tune_malloc
from dvla.common.secagg_round import Roster
from dvla.common.streams import codec_format, scope_format
from dvla.common.tensors import Manifest, TensorSpec, bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server.aggregate import BLOCK_ELEMS, SpooledUpdate, aggregate
from dvla.server.privacy import DPStrategy
from dvla.server.secagg import Unmasking, fold_masked
from dvla.server.strategies.fedavg import FedAvg
from dvla.v1 import federation_pb2 as pb

sys.path.insert(0, str(Path(__file__).resolve().parent))
from privacy_report import DELTA_STD, Case, label, report

CONFIG_HASH = "bench-privacy"
NOISE_KEY = bytes(range(32))


def _privacy(secagg: bool) -> PrivacyConfig:
    p: dict[str, Any] = {
        "mechanism": "gaussian",
        "clip_norm": 1.0,
        "noise_multiplier": 1.0,
        "target_delta": 1e-5,
    }
    if secagg:
        p["secure_aggregation"] = {}
    return PrivacyConfig.model_validate(p)


class Backend:
    """The stand-in of a policy backend: one flat float32 delta."""

    def __init__(self, delta: np.ndarray) -> None:
        self.delta = delta

    def read_delta(self, name: str, a: int, b: int) -> np.ndarray:
        return self.delta[a:b]


def make_delta(n: int, site: int) -> np.ndarray:
    x = np.random.default_rng(1000 + site).standard_normal(n, dtype=np.float32)
    x *= np.float32(DELTA_STD)
    return x


def stream_of(delta: np.ndarray, chunk: int) -> ScopeStream:
    manifest = Manifest.of([TensorSpec("delta", (delta.size,), "float32")])
    backend: Any = Backend(delta)
    return ScopeStream(manifest, backend, chunk)


def median(xs: list[float]) -> float:
    return statistics.median(xs)


class PeakRSS:
    """The process's RSS above its level at entry, sampled every 5 ms."""

    def __init__(self) -> None:
        self.proc = psutil.Process()
        self.peak = 0

    def __enter__(self) -> PeakRSS:
        self.base = self.proc.memory_info().rss
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self.proc.memory_info().rss - self.base)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, self.proc.memory_info().rss - self.base)


# ---------------------------------------------------------------------------- the site


def site_plain(delta: np.ndarray, t: TransferConfig) -> tuple[float, float, int, int]:
    """(cast s, encode s, raw bytes, wire bytes) of one plain upload."""
    stream = stream_of(delta, t.chunk_size_bytes)
    fmt = scope_format(t, stream.manifest, "delta")
    enc = ChunkEncoder(fmt, t.zstd_level)
    cast = encode = 0.0
    wire = 0
    for seq in range(fmt.num_chunks):
        t0 = time.perf_counter()
        raw = stream.delta_chunk(seq)
        t1 = time.perf_counter()
        wire += len(enc.encode(seq, raw).frame)
        cast, encode = cast + t1 - t0, encode + time.perf_counter() - t1
    return cast, encode, fmt.total_raw_bytes, wire


@dataclass
class MaskedPass:
    mask_s: float
    zstd_s: float
    deal_s: float
    raw: int
    wire: int
    dealt_bytes: int


def site_masked(
    mr: MaskedRound, delta: np.ndarray, t: TransferConfig, spool: Path | None
) -> MaskedPass:
    """One site's masked upload: MaskedRound.chunk, zstd, dealt(); spooled if asked."""
    stream = stream_of(delta, t.chunk_size_bytes)
    fmt = codec_format(t, MASKED, delta.size)
    enc = ChunkEncoder(fmt, t.zstd_level)
    mask = zstd = 0.0
    wire = 0
    with open(spool, "wb") if spool else open(os.devnull, "wb") as out:
        for seq in range(fmt.num_chunks):
            t0 = time.perf_counter()
            raw = mr.chunk(stream, seq, fmt.chunk_size)
            t1 = time.perf_counter()
            wire += len(enc.encode(seq, raw).frame)
            mask, zstd = mask + t1 - t0, zstd + time.perf_counter() - t1
            if spool:
                out.write(raw)
    t0 = time.perf_counter()
    dealt = mr.dealt()
    deal = time.perf_counter() - t0
    return MaskedPass(mask, zstd, deal, fmt.total_raw_bytes, wire, dealt.ByteSize())


def mask_breakdown(mr: MaskedRound, delta: np.ndarray, t: TransferConfig) -> dict[str, float]:
    """MaskedRound.chunk's steps timed apart with the primitives it calls."""
    per = MASKED.records_per_chunk(t.chunk_size_bytes) * MASKED.block
    seeds = [mr.self_seed] + [s for s, _ in mr.peers]
    ks = np.empty(per, np.uint32)
    out = np.empty(per, np.uint32)
    got = {"bf16": 0.0, "fixed": 0.0, "keystream": 0.0}
    for start in range(0, delta.size, per):
        x = delta[start : start + per]
        t0 = time.perf_counter()
        y = bf16_bits_to_f32(f32_to_bf16_bits(x))
        t1 = time.perf_counter()
        mr.roster.fp.encode(y, mr.weight, out[: x.size])
        t2 = time.perf_counter()
        for s in seeds:
            sa.prg_into(s, start, ks[: x.size])
        t3 = time.perf_counter()
        got["bf16"] += t1 - t0
        got["fixed"] += t2 - t1
        got["keystream"] += t3 - t2
    return got


def clip_stage(delta: np.ndarray, t: TransferConfig) -> float:
    """The secagg site's central-DP stage: the delta's norm, then each chunk scaled."""
    stream = stream_of(delta, t.chunk_size_bytes)
    per = MASKED.records_per_chunk(t.chunk_size_bytes) * MASKED.block
    x = np.empty(per, np.float32)
    t0 = time.perf_counter()
    stage = SiteStage(1.0, 0.0, 0)
    stage.prepare(delta_pieces(stream.pieces, stream.backend.read_delta, delta.size))
    for start in range(0, delta.size, per):
        part = x[: min(per, delta.size - start)]
        part[...] = delta[start : start + part.size]
        stage.apply(part, start)
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------- the round


def make_sites(root: Path, k: int) -> list[SiteSecAgg]:
    return [SiteSecAgg(f"site-{i:02d}", root / f"site-{i:02d}", CONFIG_HASH) for i in range(k)]


def masked_rounds(sites: list[SiteSecAgg], round: int) -> tuple[Roster, list[MaskedRound]]:
    """Round ``round``'s roster, as the server makes it and each site checks it."""
    peers = {s.site_id: (s.public_key(), 1.0 / len(sites)) for s in sites}
    roster = Roster.make(CONFIG_HASH, round, peers, None, 1.0)
    plan = pb.RoundPlan(round=round, secagg=roster.to_pb())
    return roster, [s.round(plan) for s in sites]


def unmask_cost(sites: list[SiteSecAgg], round: int, drop: bool) -> tuple[float, float]:
    """(one site's answer s, the server's checks and reconstruction s) of one unmasking."""
    roster, mrs = masked_rounds(sites, round)
    live = sites[:-1] if drop else sites
    dealt = {s.site_id: mr.dealt() for s, mr in zip(sites, mrs, strict=True)}
    u = Unmasking(roster, [s.site_id for s in live], dealt, time.monotonic())
    answers, server = [], 0.0
    for s in live:
        req = u.request_for(s.site_id)
        assert req is not None
        t0 = time.perf_counter()
        reply = s.answer(req)
        t1 = time.perf_counter()
        u.accept(s.site_id, reply)
        answers.append(t1 - t0)
        server += time.perf_counter() - t1
    t0 = time.perf_counter()
    seeds, _ = u.result()
    server += time.perf_counter() - t0
    assert seeds == [mr.self_seed for mr in mrs[: len(live)]]
    return median(answers), server


def timed(fn: Callable[[], object], reset: Callable[[], None], reps: int) -> tuple[float, int]:
    """(median s, peak RSS delta bytes) of ``fn`` over ``reps`` runs, ``reset`` before each."""
    secs, peak = [], 0
    for _ in range(reps):
        reset()
        with PeakRSS() as m:
            t0 = time.perf_counter()
            fn()
            secs.append(time.perf_counter() - t0)
        peak = max(peak, m.peak)
    return median(secs), peak


def run_sites(case: Case, tmp: Path, t: TransferConfig, reps: int, plain: Any) -> list[Any]:
    """Every site's delta spooled both ways (timing each masked pass); the spools."""
    n, k = case.n, case.k
    sites = make_sites(tmp / "state", k)
    roster, mrs = masked_rounds(sites, 1)
    ups, paths, passes = [], [], []
    for i, mr in enumerate(mrs):
        delta = make_delta(n, i)
        p = tmp / f"site-{i}.bf16"
        f32_to_bf16_bits(delta).tofile(p)
        ups.append(SpooledUpdate(mr.owner.site_id, p, 1.0))
        paths.append(tmp / f"site-{i}.masked")
        passes.append(site_masked(mr, delta, t, paths[-1]))
        if i == 0:
            delta0 = delta
    passes += [site_masked(mrs[0], delta0, t, None) for _ in range(max(0, reps - k))]
    parts = mask_breakdown(mrs[0], delta0, t)
    clip = median([clip_stage(delta0, t) for _ in range(reps)])
    sec = median([p.mask_s + p.zstd_s + p.deal_s for p in passes])
    case.site = {"plain": plain["site"], "secagg": sec, "secagg+dp": sec + clip}
    case.parts = {
        **{f"plain {name}": v for name, v in plain["parts"].items()},
        "mask": median([p.mask_s for p in passes]),
        "zstd": median([p.zstd_s for p in passes]),
        "deal": median([p.deal_s for p in passes]),
        "clip": clip,
        **parts,
    }
    case.bytes = {
        "plain raw": plain["raw"],
        "plain wire": plain["wire"],
        "masked raw": passes[0].raw,
        "masked wire": passes[0].wire + passes[0].dealt_bytes,
        "masked zstd": passes[0].wire,
        "dealt": passes[0].dealt_bytes,
    }
    return [sites, roster, mrs, ups, paths]


def run_folds(case: Case, spooled: list[Any], reps: int) -> None:
    sites, roster, mrs, ups, paths = spooled
    n, k = case.n, case.k
    master = np.zeros(n, np.float32)
    w = [1.0 / k] * k
    seeds = [mr.self_seed for mr in mrs]

    def reset() -> None:
        master.fill(0)

    def plain(strategy: Any, clip: float | None = None) -> Callable[[], object]:
        return lambda: aggregate(master, ups, strategy, {}, 1, clip)

    def masked(strategy: Any, live: int, corr: list[tuple[bytes, int]]) -> Callable[[], object]:
        fp = roster.fp
        return lambda: fold_masked(
            master, paths[:live], w[:live], fp, seeds[:live], corr, strategy, {}, 1
        )

    dp = DPStrategy(FedAvg(), _privacy(False), NOISE_KEY)
    dp_sec = DPStrategy(FedAvg(), _privacy(True), NOISE_KEY)
    case.fold["plain"] = timed(plain(FedAvg()), reset, reps)
    want = master.copy()
    case.fold["plain+dp"] = timed(plain(dp, dp.server_clip), reset, reps)
    case.fold["noise"] = timed(lambda: noise_alone(dp, n, k), reset, reps)
    case.fold["secagg"] = timed(masked(FedAvg(), k, []), reset, reps)
    case.check = float(np.abs(master - want).max())
    bound = k * roster.fp.step + 1e-6 * float(np.abs(want).max())
    if not case.check <= bound:
        raise RuntimeError(
            f"the masked fold differs from the plain one by {case.check:.3g}, past the "
            f"fixed point's bound {bound:.3g}: the masks did not cancel"
        )
    if k - 1 >= roster.threshold:
        # What the K-1 survivors reveal for the last site: their pairwise seed with it.
        d = mrs[-1].owner
        corr = [
            (
                mr.owner.keys.pair_seed(d.public_key(), roster.context),
                sa.pair_sign(mr.owner.site_id, d.site_id),
            )
            for mr in mrs[:-1]
        ]
        case.fold["secagg dropped"] = timed(masked(FedAvg(), k - 1, corr), reset, reps)
    case.fold["secagg+dp"] = timed(masked(dp_sec, k, []), reset, reps)
    for drop in (False, True):
        if drop and k - 1 < roster.threshold:
            continue
        got = [unmask_cost(sites, 2 + 2 * r + drop, drop) for r in range(reps)]
        case.unmask["dropped" if drop else "all"] = (
            median([a for a, _ in got]),
            median([s for _, s in got]),
        )


def noise_alone(dp: DPStrategy, n: int, k: int) -> None:
    for start in range(0, n, BLOCK_ELEMS):
        dp.noise(1, start, min(BLOCK_ELEMS, n - start), k)


def warm_up(t: TransferConfig) -> None:
    """Load the kernels, zstd contexts and OpenSSL's ChaCha20 before anything is timed."""
    with tempfile.TemporaryDirectory(prefix="dvla-bench-privacy-") as d:
        c = Case(1 << 18, 2)
        plain = plain_site(c.n, t, 1)
        run_folds(c, run_sites(c, Path(d), t, 1, plain), 1)


def plain_site(n: int, t: TransferConfig, reps: int) -> dict[str, Any]:
    delta = make_delta(n, 0)
    got = [site_plain(delta, t) for _ in range(reps)]
    return {
        "site": median([c + e for c, e, _, _ in got]),
        "parts": {"cast": median([c for c, *_ in got]), "encode": median([g[1] for g in got])},
        "raw": got[0][2],
        "wire": got[0][3],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", type=float, nargs="+", default=[10e6, 100e6])
    ap.add_argument("--sites", type=int, nargs="+", default=[2, 8])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="write the markdown report here")
    a = ap.parse_args()
    if min(a.sites) < 2 or a.repeats < 1:
        ap.error("--sites: each at least 2 (secure aggregation's least); --repeats: >= 1")
    tune_malloc()  # as the daemons run: freed chunk buffers are reused, not mapped afresh
    t0 = time.perf_counter()
    t = TransferConfig()
    warm_up(t)
    cases = []
    for n in (int(x) for x in a.params):
        plain = plain_site(n, t, a.repeats)
        for k in a.sites:
            with tempfile.TemporaryDirectory(prefix="dvla-bench-privacy-") as d:
                c = Case(n, k)
                run_folds(c, run_sites(c, Path(d), t, a.repeats, plain), a.repeats)
            print(f"{label(n)} x {k} sites: masked fold - plain fold max |diff| {c.check:.2e}")
            cases.append(c)
    text = report(
        cases,
        "python bench/privacy.py " + " ".join(sys.argv[1:]),
        a.repeats,
        time.perf_counter() - t0,
    )
    print(text)
    if a.out is not None:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
