"""The results file of bench/codec_lossless.py: the tables, the adoption rule and its
arithmetic (issue 30, item 3)."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

import blosc2
import zstandard

from dvla.common.config import TransferConfig

GB = 1e9  # raw bf16 bytes (500 M elements)
LINK_BPS = 1e9  # the 1 Gbit/s link of the adoption rule
MARGIN = 0.05  # a candidate must beat today's by this much: the CPU figures are this noisy
CHUNK = TransferConfig().chunk_size_bytes
BASELINE = "today: wire path (XXH3 + planes + zstd profile)"


def judged(row: dict[str, float], xxh: float, checksummed: bool) -> dict[str, float]:
    """The adoption figures per GB of raw bf16, one encode and one decode (a site's upload,
    or the broadcast to one site): the 1 Gbit/s round time, as wire time plus both ends'
    CPU (``t1g``, no overlap credited: a smaller stream must save more wire time than its
    CPU costs) and as the slowest of the three stages (``pipe``: chunks are encoded, sent
    and decoded concurrently, so a cheaper but larger stream gains nothing while the
    link is the bottleneck), and the loopback CPU."""
    extra = 0.0 if checksummed else xxh
    enc, dec = row["enc_cpu"] + extra, row["dec_cpu"] + extra
    wire = 8 * GB / row["ratio"] / LINK_BPS
    return {"wire_s": wire, "cpu": enc + dec, "t1g": wire + enc + dec, "pipe": max(wire, enc, dec)}


def decide(results: dict[str, dict[str, dict[str, Any]]], real: list[str]) -> list[str]:
    """Candidates that beat today's by MARGIN on every real delta: on both estimates of the
    1 Gbit/s round time and on loopback CPU."""
    wins = []
    names = next(iter(results.values())).keys()
    for name in names:
        if name.startswith("today") or results[real[0]][name].get("whole_stream"):
            continue
        ok = True
        for inp in real:
            base, r = results[inp][BASELINE], results[inp][name]
            ok &= all(r[k] < (1 - MARGIN) * base[k] for k in ("t1g", "pipe", "cpu"))
        if ok:
            wins.append(name)
    return wins


def table(rows: dict[str, dict[str, Any]]) -> list[str]:
    base = rows[BASELINE]
    out = [
        "| codec | ratio | enc CPU-s/GB | dec CPU-s/GB | enc wall s/GB | dec wall s/GB "
        "| wire s/GB at 1 Gbit/s | round CPU-s/GB | 1 Gbit/s round s/GB, serial | vs today "
        "| pipelined | vs today |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in sorted(rows.items(), key=lambda kv: kv[1]["t1g"]):
        out.append(
            f"| {name} | {r['ratio']:.3f} | {r['enc_cpu']:.2f} | {r['dec_cpu']:.2f} "
            f"| {r['enc_wall']:.2f} | {r['dec_wall']:.2f} | {r['wire_s']:.2f} | {r['cpu']:.2f} "
            f"| {r['t1g']:.2f} | {r['t1g'] / base['t1g']:.2f}x "
            f"| {r['pipe']:.2f} | {r['pipe'] / base['pipe']:.2f}x |"
        )
    return out


def machine_line() -> str:
    return (
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"zstandard {zstandard.__version__} (libzstd {zstandard.ZSTD_VERSION}), "
        f"blosc2 {blosc2.__version__}"
    )


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def decision(results: dict[str, dict[str, dict[str, Any]]], real: list[str]) -> list[str]:
    wins = decide(results, real)
    out = [
        "## Decision",
        "",
        "The rule (issue 30): adopt a codec as the default lossless codec only if it wins on "
        "the 1 Gbit/s round time and on loopback CPU. Per GB of raw bf16 through one encode "
        "and one decode (a 100 M-parameter stream is 0.2 GB):",
        "",
        "- 1 Gbit/s round, serial = 8 / ratio (wire s) + encode CPU + decode CPU: no overlap "
        "credited, so a smaller stream must save more wire time than its CPU costs;",
        "- 1 Gbit/s round, pipelined = max(wire, encode, decode): chunks are encoded, sent "
        "and decoded concurrently, so a cheaper but larger stream gains nothing while the "
        "link is the bottleneck;",
        "- loopback CPU = encode + decode CPU.",
        "",
        "Candidates that do not compute the wire's XXH3-64 are charged it on both ends. A win "
        f"must be by more than {MARGIN:.0%} on all three, on each real delta; a "
        "whole-stream frame is not eligible (our chunks are resumable, checksummed units).",
        "",
    ]
    for inp in real:
        rows = results[inp]
        b = rows[BASELINE]
        eligible = [r for r in rows.values() if not r["whole_stream"]]
        fastest = min(eligible, key=lambda r: r["t1g"])
        leanest = min(eligible, key=lambda r: r["cpu"])
        out.append(
            f"- **{inp}**: today {b['wire_s']:.2f} + {b['cpu']:.2f} = **{b['t1g']:.2f} s/GB** "
            f"serial, {b['pipe']:.2f} pipelined (ratio {b['ratio']:.3f}), {b['cpu']:.2f} "
            f"CPU-s/GB on loopback. Fastest serial: {fastest['name']}, "
            f"{fastest['wire_s']:.2f} + {fastest['cpu']:.2f} = {fastest['t1g']:.2f} s/GB "
            f"({fastest['t1g'] / b['t1g']:.2f}x), {fastest['pipe']:.2f} pipelined "
            f"({fastest['pipe'] / b['pipe']:.2f}x). Least CPU: {leanest['name']}, "
            f"{leanest['cpu']:.2f} CPU-s/GB ({leanest['cpu'] / b['cpu']:.2f}x), "
            f"{leanest['t1g']:.2f} s/GB serial ({leanest['t1g'] / b['t1g']:.2f}x) and "
            f"{leanest['pipe']:.2f} pipelined ({leanest['pipe'] / b['pipe']:.2f}x)."
        )
    out.append("")
    if wins:
        out.append(
            "**Winners on all three: " + ", ".join(wins) + ".** Adopting one is the lead's "
            "call (below); this bench does not change the default."
        )
    else:
        out.append(
            "**No candidate wins on all three: the default stays `zstd_byte_shuffle` with "
            "the plane profile (`zstd_level: null`).**"
        )
    return out


def write_report(
    path: Path,
    results: dict[str, dict[str, dict[str, Any]]],
    sizes: dict[str, dict[str, float]],
    meta: dict[str, Any],
) -> None:
    real = [k for k in results if k.startswith("tiny")]
    lines = [
        "# Lossless codecs for the bf16 delta stream",
        "",
        f"{meta['date']}; `{meta['command']}`; {meta['wall']:.0f} s. {machine_line()}.",
        f"Load average (1, 5, 15 min) before: {meta['load0']}; after: {meta['load1']} "
        "(other sessions share the 2 cores: CPU-s are the figures to trust, wall s/GB "
        "swings with the load).",
        "",
        f"Per GB = per 10^9 raw bf16 bytes (500 M elements), every codec per chunk of "
        f"{CHUNK // 2**20} MiB (the wire's default `transfer.chunk_size_bytes`) unless marked "
        "whole stream. CPU = process CPU time over all threads (`time.process_time`), so "
        "2-thread rows show the CPU they burn, and wall what they save. `today` is the wire's "
        "own ChunkEncoder.encode / decode_chunk (XXH3-64, byte planes, zstd plane profile, "
        "frame and span checks); the other rows are the bare codec, and the round columns add "
        "the XXH3-64 of both ends to them.",
        "",
        "| input | elements | bf16 MB | chunks | rms | zero elements | XXH3-64 CPU-s/GB |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for k, s in sizes.items():
        lines.append(
            f"| {k} | {s['numel']:,.0f} | {s['numel'] * 2 / 1e6:.2f} | {s['chunks']:.0f} "
            f"| {s['rms']:.2e} | {s['zeros']:.1%} | {s['xxh']:.3f} |"
        )
    lines += [
        "",
        "Real deltas: the demo's tiny SmolVLA (its scope: "
        f"{sizes[real[0]]['numel']:,.0f} parameters, one chunk) on site-0's shard, "
        "trained - initial after 20 and 250 local steps. Synthetic: a normal(0, 0.02) "
        "delta, and a small update of 64 tensors with log-uniform scales 1e-5..1e-3, "
        "Laplace tails and 7 % frozen elements, like the real scope's.",
        "",
    ]
    lines += [*decision(results, real), ""]
    lines += [
        "What adopting a Blosc2 mode would take (had one won): a new `transfer.compression` "
        "value (TransferConfig's Literal, common/codec.py's COMPRESSIONS, a new "
        "`COMPRESSION_*` in proto/dvla/v1 and its map in common/wire.py, the config schema); "
        "a chunk frame that is a Blosc2 chunk instead of a zstd frame, so decode_chunk's "
        "bomb check reads the declared size from `blosc2.get_cbuffer_sizes` before "
        "decompressing; sites of the previous version refuse the new value, so it cannot "
        "be a silent default for mixed fleets.",
        "",
    ]
    for inp, rows in results.items():
        lines += [f"## {inp}", "", *table(rows), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
