"""bench/results/codecs.md and its PNGs, from the parts bench/codecs.py wrote
(bench/results/codecs_<part>.json): each part keeps its own command, date and machine."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
MB = 1e6
# The brief's targets (issue 26), reported against, not tuned to: hold-out loss within
# this fraction of bf16's at no more than this fraction of its upload wire bytes.
TARGETS = {"int8+EF": (0.02, 0.55), "int4+EF": (0.05, 0.30)}


def machine() -> str:
    load = os.getloadavg()[0]
    return (
        f"{platform.machine()}, {os.cpu_count()} cores shared with other work (load average "
        f"{load:.1f} at the end), Python {platform.python_version()}, {platform.system()}"
    )


def _load(part: str) -> dict[str, Any] | None:
    p = RESULTS / f"codecs_{part}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _head(part: dict[str, Any]) -> list[str]:
    return [
        f"`{part['command']}`, {part['date']}, {part['seconds']:.0f} s; {part['machine']}.",
        "",
    ]


def size_section(part: dict[str, Any]) -> list[str]:
    counts: dict[str, int] = part["counts"]
    lines = ["## Bytes per round (one site's upload)", "", *_head(part)]
    lines += [
        "Per-element bytes are measured on each delta as a site sends it (the delta cast "
        "or coded chunk by chunk, `transfer` defaults: 4 MiB chunks, zstd as "
        "`scope_format` gives: byte-shuffled zstd for bf16, plain zstd over a codec's "
        "records); a scope's MB are those per-element figures x its full-size parameter "
        "count (`experiment/payload.py`, meta device): "
        + ", ".join(f"{k} {v / 1e6:,.1f} M" for k, v in counts.items())
        + ". Raw bytes are exact at any size (fixed-size records); wire bytes assume the "
        "full-size delta compresses as the measured one does. Error feedback does not "
        "change a round's size (round 1 codes the delta alone). x bf16: wire bytes "
        "against bf16's on the same delta.",
        "",
    ]
    lines += [
        "Raw MB per round (exact, from the codec's record size):",
        "",
        "| codec | " + " | ".join(f"{k} raw MB" for k in counts) + " | x bf16 |",
        "|" + "---|" * (2 + len(counts)),
    ]
    first = next(iter(counts))
    for v, by in part["raw_scope"].items():
        ratio = by[first] / part["raw_scope"]["bf16"][first]
        cells = [v, *(f"{by[k] / MB:,.1f}" for k in counts), f"{ratio:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    deltas = list(dict.fromkeys(r["delta"] for r in part["rows"]))
    for d in deltas:
        rows = [r for r in part["rows"] if r["delta"] == d]
        base = next(r for r in rows if r["variant"] == "bf16")
        lines += [
            f"### {d} ({rows[0]['numel']:,} elements, rms {rows[0]['rms']:.2e})",
            "",
            "| codec | raw B/elem | wire B/elem | x bf16 (wire) | "
            + " | ".join(f"{k} wire MB" for k in counts)
            + " |",
            "|" + "---|" * (4 + len(counts)),
        ]
        for r in rows:
            cells = [
                r["variant"],
                f"{r['raw_per_elem']:.4f}",
                f"{r['wire_per_elem']:.4f}",
                f"{r['wire_per_elem'] / base['wire_per_elem']:.3f}",
            ]
            cells += [f"{r['wire_per_elem'] * n / MB:,.1f}" for n in counts.values()]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def cost_section(part: dict[str, Any]) -> list[str]:
    rows = part["rows"]
    n = rows[0]["numel"]
    lines = ["## CPU cost", "", *_head(part)]
    lines += [
        "CPU seconds (`time.process_time`; the bench runs each path on one thread) per GB "
        "(1e9 bytes) of float32 "
        f"delta, i.e. per 250 M elements, over 2 synthetic N(0, 0.02) deltas of "
        f"{n / 1e6:.0f} M elements. Site: the round's delta chunks as client/site.py makes "
        "them (`ScopeStream.coded_delta_chunk`: codec.encode of delta + residual, decode, "
        "the new residual; bf16: `delta_chunk`'s cast) and `ChunkEncoder.encode` (xxh3, "
        "zstd); the site spool's disk writes are left out. Server receive: `decode_chunk` "
        "(zstd, xxh3 check, bf16's byte planes joined), `codec.check` of each chunk and "
        "its write into the spool file (page cache); fold: `aggregate` (FedAvg, 2 sites) "
        "over `SpooledUpdate(..., codec)` from page-cached spools, the lossy ones decoded "
        "a fold block at a time. x bf16: against bf16's cast + zstd, receive and fold in "
        "the same run. One measurement per cell on a shared machine: a second run of the "
        "same command moved cells by up to about 30 % (topk's site encode most), not the "
        "order.",
        "",
        "| codec | site encode s/GB | x bf16 | server receive s/GB | x bf16 | server fold s/GB "
        "| x bf16 | wire B/elem |",
        "|" + "---|" * 8,
    ]
    base = next(r for r in rows if r["variant"] == "bf16")
    for r in rows:
        cells = [r["variant"]]
        for k in ("site_s_per_gb", "receive_s_per_gb", "fold_s_per_gb"):
            cells += [f"{r[k]:.2f}", f"{r[k] / base[k]:.2f}"]
        cells.append(f"{r['wire_per_elem']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _cumulative(rounds: list[dict[str, Any]], both: bool) -> list[float]:
    total, out = 0.0, []
    for r in rounds:
        total += (r["bytes_up_wire"] or 0) + ((r["bytes_down_wire"] or 0) if both else 0)
        out.append(total)
    return out


def _raw_up(rounds: list[dict[str, Any]]) -> float:
    return float(sum(r["bytes_up_raw"] or 0 for r in rounds))


def _reach(rounds: list[dict[str, Any]], target: float, both: bool) -> str:
    cum = _cumulative(rounds, both)
    for r, c in zip(rounds, cum, strict=True):
        if r["val_loss"] is not None and r["val_loss"] <= target:
            return f"{c / MB:.2f} (r{r['round']})"
    return "not reached"


def convergence_summary(part: dict[str, Any]) -> list[dict[str, Any]]:
    runs = {k: v for k, v in part["runs"].items() if v["rounds"]}
    if "bf16" not in runs:
        return []
    base = runs["bf16"]["rounds"]
    b_val, b_up = base[-1]["val_loss"], _cumulative(base, False)[-1]
    b_both = _cumulative(base, True)[-1]
    out = []
    for label, run in runs.items():
        rs = run["rounds"]
        vals = [r["val_loss"] for r in rs if r["val_loss"] is not None]
        up, both = _cumulative(rs, False)[-1], _cumulative(rs, True)[-1]
        out.append(
            {
                "label": label,
                "rounds": len(rs),
                "exit": run["exit"],
                "final_val": rs[-1]["val_loss"],
                "val_vs_bf16": rs[-1]["val_loss"] / b_val - 1,
                "mean_val_last5": sum(vals[-5:]) / len(vals[-5:]),
                "final_train": rs[-1]["train_loss"],
                "up_mb": up / MB,
                "up_x": up / b_up,
                "up_raw_x": _raw_up(rs) / _raw_up(base),
                "both_mb": both / MB,
                "both_x": both / b_both,
                "reach_up": _reach(rs, b_val, False),
                "reach_both": _reach(rs, b_val, True),
                "reach_up_1pct": _reach(rs, 1.01 * b_val, False),
                "drift": run.get("master_rms_diff"),
                "differs": run.get("bf16_differs"),
            }
        )
    return out


def _opt(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def convergence_section(part: dict[str, Any]) -> list[str]:
    lines = ["## Convergence (tiny SmolVLA, 2 sites, `decent-vla run`)", "", *_head(part)]
    lines += [
        "configs/demo.yaml (the tiny SmolVLA, full scope, 20 local steps a round, batch 4, "
        "synthetic LIBERO-like data, task round-robin over 2 sites, a 25 % hold-out per "
        f"site) for {part['rounds']} rounds under each `transfer.delta_codec`, real "
        "dvla-server and dvla-client processes on loopback. Hold-out loss: rounds.jsonl's "
        "`val_loss`, the sites' mean of the policy's loss on their held-out episodes, "
        "measured by each site after its local steps of the round (from the global of the "
        "round before). Upload: both sites' delta wire bytes (what the codec changes); "
        "up+down adds the broadcast, bf16 in every run unless its label says otherwise. "
        "'to reach bf16': cumulative wire MB at the first round whose hold-out loss is at "
        "or below the bf16 run's final one (round in brackets), or within 1 % of it. "
        "Every run has the same seeds, data and "
        "schedule, so the codec is the only difference: the last two columns compare the "
        "final float32 master with the bf16 run's (rms of the difference; the fraction of "
        "elements whose bfloat16 image, what a broadcast sends, differs).",
        "",
        "| run | rounds | final hold-out | vs bf16 | mean last 5 | final train | upload MB "
        "| x bf16 | up+down MB | x bf16 | upload MB to reach bf16 | up+down MB to reach "
        "| upload MB to within 1 % of it | final master rms diff vs bf16 "
        "| its bf16 image differs |",
        "|" + "---|" * 15,
    ]
    summary = convergence_summary(part)
    for s in summary:
        failed = "" if s["exit"] == 0 else f" (exit {s['exit']})"
        lines.append(
            f"| {s['label']}{failed} | {s['rounds']} | {s['final_val']:.5f} "
            f"| {100 * s['val_vs_bf16']:+.3f} % "
            f"| {s['mean_val_last5']:.4f} | {s['final_train']:.4f} | {s['up_mb']:.2f} "
            f"| {s['up_x']:.3f} | {s['both_mb']:.2f} | {s['both_x']:.3f} | {s['reach_up']} "
            f"| {s['reach_both']} | {s['reach_up_1pct']} | {_opt(s['drift'], '.2e')} "
            f"| {_opt(s['differs'], '.1%')} |"
        )
    lines.append("")
    for s in summary:
        if s["label"] in TARGETS:
            tol, ratio = TARGETS[s["label"]]
            ok = s["val_vs_bf16"] <= tol and s["up_x"] <= ratio  # lower loss is within
            lines.append(
                f"- Target {s['label']}: final hold-out within {100 * tol:.0f} % of bf16 at "
                f"<= {ratio}x its upload wire bytes. Measured {100 * s['val_vs_bf16']:+.3f} % "
                f"at {s['up_x']:.3f}x (raw upload bytes {s['up_raw_x']:.3f}x; wire up+down "
                f"{s['both_x']:.3f}x): "
                f"{'met' if ok else 'not met'}."
            )
    return [*lines, ""]


def plot_convergence(part: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {k: v["rounds"] for k, v in part["runs"].items() if v["rounds"]}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), dpi=80)
    for label, rs in runs.items():
        x = [r["round"] for r in rs]
        axes[0].plot(x, [r["val_loss"] for r in rs], "-", label=label)
        axes[1].plot(x, [r["train_loss"] for r in rs], "-", label=label)
    axes[0].set_ylabel("hold-out loss (val_loss)")
    axes[1].set_ylabel("train loss")
    for ax in axes:
        ax.set_xlabel("round")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "codecs_loss_round.png")
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), dpi=80)
    for label, rs in runs.items():
        for ax, both in zip(axes, (False, True), strict=True):
            cum = [c / MB for c in _cumulative(rs, both)]
            ax.plot(cum, [r["val_loss"] for r in rs], "-", label=label)
    axes[0].set_xlabel("cumulative upload wire MB (2 sites)")
    axes[1].set_xlabel("cumulative upload + download wire MB (2 sites)")
    for ax in axes:
        ax.set_ylabel("hold-out loss (val_loss)")
        ax.set_xscale("log")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "codecs_loss_bytes.png")
    plt.close(fig)


def write_report() -> str:
    """Rebuild codecs.md (and the PNGs) from the parts present; returns the text."""
    lines = [
        "# Lossy delta codecs against bf16 (issue 26)",
        "",
        "Written by `bench/codecs.py` (each part's command below; "
        "`python bench/codecs.py` runs all three). Figures as measured; ratios are against "
        "bf16 measured in the same run.",
        "",
    ]
    size, cost, conv = _load("size"), _load("cost"), _load("convergence")
    if size:
        lines += size_section(size)
    if cost:
        lines += cost_section(cost)
    if conv:
        lines += convergence_section(conv)
        lines += [
            "Runs whose losses agree to a few 1e-4 or better (see the table) draw one line "
            "over another in the plots.",
            "",
            "![hold-out and train loss per round](codecs_loss_round.png)",
            "",
            "![hold-out loss against cumulative wire bytes](codecs_loss_bytes.png)",
            "",
        ]
        plot_convergence(conv)
    text = "\n".join(lines)
    (RESULTS / "codecs.md").write_text(text)
    return text
