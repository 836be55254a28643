"""Lossless codecs for the bf16 delta stream (issue 30, item 3): ratio and CPU per GB.

    python bench/codec_lossless.py [--quick] [--synthetic-elems 16e6] [--min-cpu 0.3]
                                   [--cache DIR] [--out FILE]

About 3-4 minutes here (--quick: under a minute), plus about a minute the first time, to
train the tiny SmolVLA whose deltas it caches under --cache (build/codec_lossless).

Inputs, each cast to bf16 as a site sends its delta (common/tensors.f32_to_bf16_bits):
the demo's tiny SmolVLA on site-0's shard after 20 and 250 local steps, trained - initial
over its scope (bench/codecs.py's tiny_deltas), a synthetic N(0, 0.02) delta, and a
synthetic small update (per-tensor scales, heavy tails, frozen tensors).

Candidates, each per chunk at the wire's chunk size (transfer.chunk_size_bytes' default):
today's wire path itself (ChunkEncoder.encode and decode_chunk: XXH3-64, byte planes,
zstd's plane profile), byte planes + zstd at standard levels and with long-distance
matching, plain zstd, and Blosc2 (byte shuffle or bitshuffle, with lz4 or zstd, one or
two threads). CPU is the process's (time.process_time: every thread, robust to the
other load on the machine); wall is shown beside it. The adoption rule and its arithmetic
are written into the results file. Prints figures, asserts nothing but round trips.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, cast

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import blosc2  # noqa: E402
import xxhash  # noqa: E402
import zstandard  # noqa: E402

from dvla.common.codec import (  # noqa: E402
    ChunkEncoder,
    StreamFormat,
    _shuffle,
    _unshuffle,
    decode_chunk,
)
from dvla.common.config import TransferConfig  # noqa: E402
from dvla.common.tensors import f32_to_bf16_bits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from codec_lossless_report import (  # noqa: E402
    BASELINE,
    CHUNK,
    GB,
    judged,
    loadavg,
    write_report,
)

Encode = Callable[[memoryview], bytes]
Decode = Callable[[bytes, memoryview], None]  # frame -> its raw bytes written into out


@dataclass(frozen=True, slots=True)
class Candidate:
    name: str
    encode: Encode
    decode: Decode
    whole_stream: bool = False  # one frame over the whole stream: not chunkable on our wire
    checksummed: bool = False  # computes the XXH3-64 the wire needs anyway


def zstd_planes(name: str, params: zstandard.ZstdCompressionParameters) -> Candidate:
    """Byte planes (the wire's own split) + a zstd frame."""
    c, d = zstandard.ZstdCompressor(compression_params=params), zstandard.ZstdDecompressor()

    def enc(raw: memoryview) -> bytes:
        return c.compress(_shuffle(raw, 2))

    def dec(frame: bytes, out: memoryview) -> None:
        _unshuffle(d.decompress(frame, max_output_size=len(out)), 2, out)

    return Candidate(name, enc, dec)


def zstd_plain(name: str, level: int) -> Candidate:
    c = zstandard.ZstdCompressor(level=level, write_content_size=True)
    d = zstandard.ZstdDecompressor()

    def dec(frame: bytes, out: memoryview) -> None:
        out[:] = d.decompress(frame, max_output_size=len(out))

    return Candidate(name, c.compress, dec)


def blosc(filters: list[blosc2.Filter], codec: blosc2.Codec, clevel: int, nt: int) -> Candidate:
    fname = "+".join(f.name.lower() for f in filters)
    name = f"blosc2 {fname} {codec.name.lower()} {clevel}, {nt} thread{'s' * (nt > 1)}"
    cp: dict[str, Any] = dict(
        typesize=2, clevel=clevel, codec=codec, filters=filters, filters_meta=[0] * len(filters)
    )

    def enc(raw: memoryview) -> bytes:
        return cast(bytes, blosc2.compress2(raw, nthreads=nt, **cp))  # no copy: it is bytes

    def dec(frame: bytes, out: memoryview) -> None:
        blosc2.decompress2(frame, dst=out, nthreads=nt)

    return Candidate(name, enc, dec)


def candidates(quick: bool) -> list[Candidate]:
    P = zstandard.ZstdCompressionParameters
    out = [
        zstd_planes(f"planes + zstd {lv}", P.from_level(lv, write_content_size=True))
        for lv in ((-3, 1, 3) if quick else (-3, 1, 3, 9))
    ]
    ldm = P.from_level(3, enable_ldm=True, window_log=27, write_content_size=True)
    out.append(zstd_planes("planes + zstd 3 + LDM (window 2^27)", ldm))
    whole = zstd_planes("planes + zstd 3 + LDM, whole stream", ldm)
    out.append(Candidate(whole.name, whole.encode, whole.decode, whole_stream=True))
    out.append(zstd_plain("zstd 3, no planes", 3))
    sh, bit, bd = blosc2.Filter.SHUFFLE, blosc2.Filter.BITSHUFFLE, blosc2.Filter.BYTEDELTA
    levels = {blosc2.Codec.LZ4: (5,) if quick else (1, 5, 9), blosc2.Codec.ZSTD: (1, 5)}
    if not quick:
        levels[blosc2.Codec.ZSTD] = (1, 3, 5)
    for filt in ([sh], [bit], [sh, bd]):
        for codec, lvls in levels.items():
            if filt == [sh, bd] and codec is blosc2.Codec.LZ4:
                continue  # bytedelta is Blosc2's float recipe with zstd
            for lv in lvls:
                for nt in (1, 2):
                    out.append(blosc(filt, codec, lv, nt))
    return out


# --------------------------------------------------------------------------- inputs
def bf16(x: np.ndarray) -> np.ndarray:
    return f32_to_bf16_bits(np.ascontiguousarray(x, np.float32).ravel())


def real_deltas(cache: Path) -> dict[str, np.ndarray]:
    """The tiny SmolVLA's float32 deltas after 20 and 250 steps, trained once and cached."""
    path = cache / "tiny_smolvla_deltas.npz"
    if not path.exists():
        # bench/codecs.py's training, imported by name: as a plain module "codecs" it
        # would be the standard library's.
        tiny_deltas = importlib.import_module("bench.codecs").tiny_deltas
        cache.mkdir(parents=True, exist_ok=True)
        d = tiny_deltas([20, 250], cache / "work")
        np.savez(path, **{k.split(", ")[1].replace(" ", "_"): v for k, v in d.items()})
    with np.load(path) as z:
        return {f"tiny SmolVLA, {k.replace('_', ' ')}": z[k] for k in sorted(z.files)}


def small_update(n: int, rng: np.random.Generator) -> np.ndarray:
    """A delta shaped like a fine-tuning step's: 64 tensors of uneven sizes, each with its
    own scale (log-uniform 1e-5..1e-3, the real deltas' range), Laplace tails, and the
    real scope's 7 % of frozen (all-zero) elements."""
    cuts = np.sort(rng.choice(np.arange(1, n), 63, replace=False))
    out = np.zeros(n, np.float32)
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, n], strict=True):
        if rng.random() < 0.07:
            continue
        out[a:b] = rng.laplace(0, 10 ** rng.uniform(-5, -3), b - a)
    return out


def inputs(cache: Path, n_synth: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    raw = real_deltas(cache)
    raw["synthetic N(0, 0.02)"] = rng.standard_normal(n_synth, np.float32) * 0.02
    raw["synthetic small update"] = small_update(n_synth, rng)
    return {k: bf16(v) for k, v in raw.items()}


# --------------------------------------------------------------------------- timing
def timed(fn: Callable[[], object], min_cpu: float, trials: int = 3) -> tuple[float, float]:
    """(CPU s, wall s) per call of ``fn``: the best of ``trials`` trials, each repeating it
    until ``min_cpu`` / ``trials`` CPU seconds (the best, since the other load here only
    ever adds: cache misses and stolen cycles)."""
    best_cpu = best_wall = float("inf")
    for _ in range(trials):
        reps, c0, w0 = 0, time.process_time(), time.perf_counter()
        while True:
            fn()
            reps += 1
            cpu = time.process_time() - c0
            if cpu >= min_cpu / trials or reps >= 100:
                break
        best_cpu = min(best_cpu, cpu / reps)
        best_wall = min(best_wall, (time.perf_counter() - w0) / reps)
    return best_cpu, best_wall


def spans(nbytes: int, whole: bool) -> list[tuple[int, int]]:
    step = nbytes if whole else CHUNK
    return [(o, min(o + step, nbytes)) for o in range(0, nbytes, step)]


def measure(c: Candidate, buf: np.ndarray, min_cpu: float) -> dict[str, float]:
    """Ratio and per-GB CPU / wall of encode and decode over the whole of ``buf``."""
    raw = memoryview(buf).cast("B")
    sp = spans(len(raw), c.whole_stream)
    frames = [c.encode(raw[a:b]) for a, b in sp]  # untimed: numba and zstd warm up
    dest = np.empty(len(raw), np.uint8)
    out = memoryview(dest)

    def decode() -> None:
        for (a, b), f in zip(sp, frames, strict=True):
            c.decode(f, out[a:b])

    decode()
    if not np.array_equal(dest, np.frombuffer(raw, np.uint8)):
        raise RuntimeError(f"{c.name}: the round trip changed the bytes")
    enc_cpu, enc_wall = timed(lambda: [c.encode(raw[a:b]) for a, b in sp], min_cpu)
    dec_cpu, dec_wall = timed(decode, min_cpu)
    s = GB / len(raw)
    return {
        "ratio": len(raw) / sum(map(len, frames)),
        "enc_cpu": enc_cpu * s,
        "dec_cpu": dec_cpu * s,
        "enc_wall": enc_wall * s,
        "dec_wall": dec_wall * s,
    }


def measure_wire(buf: np.ndarray, min_cpu: float, threads: int) -> dict[str, float]:
    """Today's path, exactly: ChunkEncoder (the default transfer settings) and decode_chunk
    into the receiver's buffer, chunk by chunk, checksum and header checks included."""
    t = TransferConfig()
    raw = memoryview(buf).cast("B")
    fmt = StreamFormat(t.compression, t.chunk_size_bytes, 2, len(raw))
    enc = ChunkEncoder(fmt, t.zstd_level)
    chunks = list(enc.encode_buffer(raw, threads=threads))
    dest = memoryview(np.empty(len(raw), np.uint8))

    def decode() -> None:
        for ch in chunks:
            a = ch.raw_offset
            decode_chunk(
                fmt, ch.seq, ch.seq, a, ch.raw_length, ch.frame, ch.raw_xxh3_64,
                dest[a : a + ch.raw_length],
            )  # fmt: skip

    decode()
    if bytes(dest) != bytes(raw):
        raise RuntimeError("the wire path's round trip changed the bytes")
    enc_cpu, enc_wall = timed(lambda: list(enc.encode_buffer(raw, threads=threads)), min_cpu)
    dec_cpu, dec_wall = timed(decode, min_cpu)
    s = GB / len(raw)
    return {
        "ratio": len(raw) / sum(len(c.frame) for c in chunks),
        "enc_cpu": enc_cpu * s,
        "dec_cpu": dec_cpu * s,
        "enc_wall": enc_wall * s,
        "dec_wall": dec_wall * s,
    }


def checksum_cpu(buf: np.ndarray, min_cpu: float) -> float:
    """CPU-s/GB of the XXH3-64 per chunk that the wire computes on both ends, whatever the
    codec: added to every candidate that does not compute it, to compare like with like."""
    raw = memoryview(buf).cast("B")
    sp = spans(len(raw), False)
    cpu, _ = timed(lambda: [xxhash.xxh3_64_intdigest(raw[a:b]) for a, b in sp], min_cpu)
    return cpu * GB / len(raw)


def describe(buf: np.ndarray, min_cpu: float) -> dict[str, float]:
    """Size, rms and zero share of a bf16 input, and its XXH3-64 CPU-s/GB."""
    x = buf.view(np.uint16)
    vals = (x.astype(np.uint32) << 16).view(np.float32).astype(np.float64)
    return {
        "numel": x.size,
        "chunks": len(spans(x.size * 2, False)),
        "rms": float(np.sqrt(np.mean(vals**2))),
        "zeros": float(np.mean(vals == 0)),
        "xxh": checksum_cpu(buf, min_cpu),
    }


def measure_input(
    inp: str, buf: np.ndarray, cands: list[Candidate], min_cpu: float, xxh: float
) -> dict[str, dict[str, Any]]:
    """Every candidate's row on one input, today's wire path first."""
    todo: list[tuple[str, Callable[[], dict[str, float]], bool, bool]] = [
        (BASELINE, lambda: measure_wire(buf, min_cpu, 1), True, False),
        ("today, 2 encode threads", lambda: measure_wire(buf, min_cpu, 2), True, False),
    ]
    todo += [
        (c.name, partial(measure, c, buf, min_cpu), c.checksummed, c.whole_stream) for c in cands
    ]
    rows: dict[str, dict[str, Any]] = {}
    for name, fn, checked, whole in todo:
        r: dict[str, Any] = fn()
        r.update(judged(r, xxh, checked), name=name, whole_stream=whole)
        rows[name] = r
        print(
            f"{inp:<26} {name:<44} ratio {r['ratio']:.3f}  enc {r['enc_cpu']:.2f}  "
            f"dec {r['dec_cpu']:.2f} CPU-s/GB  1G round {r['t1g']:.2f} s/GB",
            flush=True,
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer candidates and a 4 M synthetic")
    ap.add_argument("--synthetic-elems", type=float, default=16e6)
    ap.add_argument("--min-cpu", type=float, default=0.3, help="CPU s per timed figure")
    ap.add_argument("--cache", type=Path, default=ROOT / "build" / "codec_lossless")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "codec_lossless.md")
    a = ap.parse_args(argv)
    n_synth = int(4e6 if a.quick else a.synthetic_elems)
    min_cpu = min(a.min_cpu, 0.1) if a.quick else a.min_cpu
    load0, w0 = loadavg(), time.perf_counter()
    bufs = inputs(a.cache, n_synth)
    cands = candidates(a.quick)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    sizes: dict[str, dict[str, float]] = {}
    for inp, buf in bufs.items():
        sizes[inp] = describe(buf, min_cpu)
        results[inp] = measure_input(inp, buf, cands, min_cpu, sizes[inp]["xxh"])
    cmd = (
        "python bench/codec_lossless.py"
        + " "
        + " ".join(argv if argv is not None else sys.argv[1:])
    )
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "command": cmd.strip(),
        "wall": time.perf_counter() - w0,
        "load0": load0,
        "load1": loadavg(),
    }
    write_report(a.out, results, sizes, meta)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
