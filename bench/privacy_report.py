"""The report of bench/privacy.py: its tables, the round estimate and the reading.

Apart from the measurements so that each file stays one concept: this one knows only
the figures a ``Case`` holds, nothing of how they were taken.
"""

from __future__ import annotations

import datetime
import os
import platform
from dataclasses import dataclass, field

import numpy as np
import psutil

DELTA_STD = 1e-3  # a fine-tuning delta's scale: N(0, 1e-3) float32, sent as bf16
LINKS = {"1 Gb/s": 1e9, "100 Mb/s": 1e8}
MB = 1e6


@dataclass
class Case:
    n: int
    k: int
    site: dict[str, float] = field(default_factory=dict)  # path -> one site's s
    parts: dict[str, float] = field(default_factory=dict)
    bytes: dict[str, float] = field(default_factory=dict)
    fold: dict[str, tuple[float, int]] = field(default_factory=dict)  # row -> (s, RSS)
    unmask: dict[str, tuple[float, float]] = field(default_factory=dict)
    check: float = 0.0


def round_rows(c: Case) -> dict[str, dict[str, float]]:
    """Each configuration's one site + its upload (per link) + unmasking + fold, in s."""
    b, f, u = c.bytes, c.fold, c.unmask
    unmask = {k: a + s for k, (a, s) in u.items()}
    rows = {
        "plain": (c.site["plain"], b["plain wire"], 0.0, f["plain"][0]),
        "central DP": (c.site["plain"], b["plain wire"], 0.0, f["plain+dp"][0]),
        "secagg": (c.site["secagg"], b["masked wire"], unmask["all"], f["secagg"][0]),
        "secagg + DP": (c.site["secagg+dp"], b["masked wire"], unmask["all"], f["secagg+dp"][0]),
    }
    if "secagg dropped" in f:
        rows["secagg, 1 dropped"] = (
            c.site["secagg"],
            b["masked wire"],
            unmask["dropped"],
            f["secagg dropped"][0],
        )
    return {
        link: {name: s + 8 * by / rate + um + fo for name, (s, by, um, fo) in rows.items()}
        for link, rate in LINKS.items()
    }


def label(n: int) -> str:
    return f"{n / 1e6:g} M"


def tables(cases: list[Case]) -> list[str]:
    out = ["## Site: one site's upload per round (s, one thread)", ""]
    out += [
        "| params | K | plain (cast + encode) | secagg: MaskedRound.chunk | zstd | dealt() ms "
        "| secagg total | secagg / plain | DP clip stage | secagg + DP / plain |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cases:
        s, p = c.site, c.parts
        out.append(
            f"| {label(c.n)} | {c.k} | {s['plain']:.3f} ({p['plain cast']:.3f} + "
            f"{p['plain encode']:.3f}) | {p['mask']:.3f} | {p['zstd']:.3f} | "
            f"{p['deal'] * 1e3:.2f} | {s['secagg']:.3f} | {s['secagg'] / s['plain']:.1f}x | "
            f"{p['clip']:.3f} | {s['secagg+dp'] / s['plain']:.1f}x |"
        )
    out += ["", "## Where MaskedRound.chunk's time goes (site 0, steps timed apart)", ""]
    out += [
        "| params | K | bf16 round trip s | fixed point s | K ChaCha20 keystreams s "
        "| keystream elements/s | rest (reads, K mask adds) s |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cases:
        p = c.parts
        rest = p["mask"] - p["bf16"] - p["fixed"] - p["keystream"]
        out.append(
            f"| {label(c.n)} | {c.k} | {p['bf16']:.3f} | {p['fixed']:.3f} | {p['keystream']:.3f} "
            f"| {c.k * c.n / p['keystream']:.2e} | {rest:.3f} |"
        )
    out += ["", "## Bytes per site upload (MB = 10^6 B)", ""]
    out += [
        "| params | K | plain raw | plain wire | plain wire/raw | masked raw | masked zstd "
        "| masked wire/raw | dealt B | masked / plain, raw | masked / plain, wire |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cases:
        b = c.bytes
        out.append(
            f"| {label(c.n)} | {c.k} | {b['plain raw'] / MB:.1f} | {b['plain wire'] / MB:.1f} | "
            f"{b['plain wire'] / b['plain raw']:.3f} | {b['masked raw'] / MB:.1f} | "
            f"{b['masked zstd'] / MB:.1f} | {b['masked zstd'] / b['masked raw']:.5f} | "
            f"{b['dealt']:.0f} | {b['masked raw'] / b['plain raw']:.2f}x | "
            f"{b['masked wire'] / b['plain wire']:.2f}x |"
        )
    return [*out, "", *fold_tables(cases)]


FOLDS = {
    "plain": "plain: aggregate, FedAvg",
    "plain+dp": "central DP: aggregate, DPStrategy(FedAvg) (server clips, noises)",
    "noise": "of which: the DP noise alone (DPStrategy.noise per block)",
    "secagg": "secagg: fold_masked, K inputs, K self seeds",
    "secagg dropped": "secagg, 1 dropped: K-1 inputs, K-1 seeds + K-1 corrections",
    "secagg+dp": "secagg + DP: fold_masked, DPStrategy(FedAvg) (sites clip)",
}


def fold_tables(cases: list[Case]) -> list[str]:
    out = ["## Server fold per round", ""]
    out += [
        "| params | K | fold | s | / plain | peak RSS delta MB |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for c in cases:
        base = c.fold["plain"][0]
        for key, (s, rss) in c.fold.items():
            out.append(
                f"| {label(c.n)} | {c.k} | {FOLDS[key]} | {s:.3f} | {s / base:.2f}x "
                f"| {rss / MB:.0f} |"
            )
    out += ["", "## Unmasking: the sites' answers and the server's checks (scope-independent)", ""]
    out += ["| K | dropped | one site's answer ms | server: checks + reconstruction ms |"]
    out += ["|---:|---:|---:|---:|"]
    by_k = {c.k: c for c in cases}
    for k, c in sorted(by_k.items()):
        for key, (a, s) in c.unmask.items():
            out.append(f"| {k} | {int(key == 'dropped')} | {a * 1e3:.1f} | {s * 1e3:.1f} |")
    out += ["", "## Round estimate (s): one site + its upload at the link + unmasking + fold", ""]
    names = ["plain", "central DP", "secagg", "secagg, 1 dropped", "secagg + DP"]
    out += ["| params | K | link | " + " | ".join(names) + " |", "|---|---:|---|" + "---:|" * 5]
    for c in cases:
        for link, r in round_rows(c).items():
            cells = [
                f"{r[n]:.2f}" + ("" if n == "plain" else f" ({r[n] / r['plain']:.2f}x)")
                if n in r
                else "n/a"
                for n in names
            ]
            out.append(f"| {label(c.n)} | {c.k} | {link} | " + " | ".join(cells) + " |")
    out += [
        "",
        "In brackets: against plain at the same link. Upload = the site's wire bytes x 8 / "
        "the link rate. The unmasking is the CPU above (one site's answer, with its reveal "
        "log's durable write, and the server's part), without its request/answer round trip. "
        "n/a: at K = 2 the threshold is 2, so a round with a site dropped does not unmask "
        "(the sum would be the other site's update).",
    ]
    return out


def reading(cases: list[Case]) -> list[str]:
    """Five sentences on the largest case, each figure taken from the tables."""
    c = max(cases, key=lambda c: (c.n, c.k))
    low = min((x for x in cases if x.n == c.n), key=lambda x: x.k)
    p, b, f, s = c.parts, c.bytes, c.fold, c.site
    r = round_rows(c)
    slow, fast = r["100 Mb/s"], r["1 Gb/s"]
    up = 8 * b["masked wire"] / LINKS["100 Mb/s"]
    site = (
        f"At {label(c.n)} parameters and K = {c.k} a secagg site spends {s['secagg']:.2f} s "
        f"on its upload against {s['plain']:.2f} s plain ({s['secagg'] / s['plain']:.1f}x): "
        f"{100 * p['keystream'] / p['mask']:.0f}% of MaskedRound.chunk is the {c.k} ChaCha20 "
        f"keystreams (the self mask and {c.k - 1} pairwise, "
        f"{c.k * c.n / p['keystream']:.2e} elements/s), the fixed point "
        f"{100 * p['fixed'] / p['mask']:.0f}%, and dealing the shares {p['deal'] * 1e3:.1f} ms"
    )
    if low.k != c.k:
        site += (
            f"; from K = {low.k} to {c.k} the chunk goes from {low.parts['mask']:.2f} to "
            f"{p['mask']:.2f} s, one keystream more per peer"
        )
    dropped = f.get("secagg dropped")
    return [
        "## Reading",
        "",
        site + ". "
        f"The masked words are {b['masked raw'] / b['plain raw']:.0f}x the bf16 bytes before "
        f"compression and incompressible (zstd wire/raw {b['masked zstd'] / b['masked raw']:.4f}"
        f"), while bf16 compresses to {b['plain wire'] / b['plain raw']:.2f} of its size: a "
        f"masked upload is {b['masked wire'] / b['plain wire']:.2f}x the plain wire bytes. "
        f"The server's fold_masked takes {f['secagg'][0] / f['plain'][0]:.1f}x aggregate's "
        "time: it reads 4 bytes per element per site instead of 2 and expands K PRG streams "
        "to take the self masks off"
        + (
            f" ({dropped[0] / f['plain'][0]:.1f}x with a site dropped: K-1 self masks and "
            "K-1 pairwise corrections)"
            if dropped
            else ""
        )
        + f"; its peak RSS delta is {f['secagg'][1] / MB:.0f} MB against "
        f"{f['plain'][1] / MB:.0f} MB plain. "
        f"Central DP's noise costs the server {f['noise'][0]:.2f} s a round, and without "
        "secagg the server clips, a norm pass over the spools: the DP fold is "
        f"{f['plain+dp'][0] / f['plain'][0]:.1f}x the plain one (with secagg the sites clip, "
        f"{p['clip']:.2f} s each). "
        f"Over a round secagg costs {fast['secagg'] / fast['plain']:.2f}x plain at 1 Gb/s "
        f"and {slow['secagg'] / slow['plain']:.2f}x at 100 Mb/s, where the masked upload "
        f"alone is {up:.1f} s of the round's {slow['secagg']:.1f} s; central DP "
        f"{fast['central DP'] / fast['plain']:.2f}x and "
        f"{slow['central DP'] / slow['plain']:.2f}x.",
        "",
    ]


def machine() -> str:
    import cryptography
    from cryptography.hazmat.backends.openssl import backend

    cpu = "unknown CPU"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return (
        f"{platform.machine()} {cpu}, nproc {len(os.sched_getaffinity(0))} (shared with other "
        f"work; load average {os.getloadavg()[0]:.1f} at the end), "
        f"{psutil.virtual_memory().total / 1e9:.1f} GB RAM, Python {platform.python_version()}, "
        f"numpy {np.__version__}, cryptography {cryptography.__version__} "
        f"({backend.openssl_version_text()})"
    )


def report(cases: list[Case], cmd: str, reps: int, wall: float) -> str:
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    head = [
        "# Privacy's cost per round: secure aggregation and central DP against plain FedAvg",
        "",
        f"`{cmd}`, {date}, {wall:.0f} s. {machine()}.",
        "",
        "In one process, one thread: sites and server measured one after the other, not "
        "beside each other (a site daemon encodes on 2 threads, ENCODE_THREADS: on free "
        "cores its wall time can be below these one-thread figures). "
        f"Delta: float32 N(0, {DELTA_STD:g}) per element (one generator per site), cast to "
        "bf16; transfer defaults (4 MiB chunks, zstd_byte_shuffle, the byte-plane profile; "
        "the masked stream: plain zstd, as common/streams.codec_format has it). "
        f"Secagg: K sites of weight 1/K, max_abs 1, the default threshold. DP: clip_norm 1, "
        f"noise_multiplier 1. Medians of {reps} runs; a site's secagg figure is the median "
        "of the K sites' passes (at least 3). Spools are read hot from the page cache. "
        "Peak RSS delta: the fold's RSS above its start (master excluded), sampled every "
        "5 ms. Round estimate: no RTTs, no broadcast (the same download in every "
        "configuration).",
        "",
    ]
    return "\n".join(head + tables(cases) + [""] + reading(cases))
