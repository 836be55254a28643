"""The figures of ``bench/site_vs_lerobot_train.py``, from its runs: pure, no torch.

A run is the dict a child returns (``lerobot_train_ref.run_child``): ``steps_per_s``,
``peak_rss_bytes``, ``losses`` (one per step, in order), ``batch_index`` (each step's frame
indices, when recorded) and, on CUDA, ``gpu_peak_bytes``. ``summarize`` makes one row of
a policy and RNG mode from the repeats of both sides; ``format_table`` and ``notes`` print
rows.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from typing import Any

GB = 1e9
SPEED_TARGET = 0.95  # site steps/s over lerobot-train's, at least (issue 28)
RSS_TARGET_GB = 0.5  # site peak RSS minus lerobot-train's, at most (issue 28)


def loss_diff(a: Sequence[float], b: Sequence[float]) -> float:
    """max |a_i - b_i| over the steps; inf when the sequences differ in length or are empty."""
    if len(a) != len(b) or not a:
        return float("inf")
    return max(abs(float(x) - float(y)) for x, y in zip(a, b, strict=True))


def first_diverging_step(a: Sequence[float], b: Sequence[float], tol: float) -> int | None:
    """The first step whose losses differ by more than ``tol`` (None: none does)."""
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if abs(float(x) - float(y)) > tol:
            return i
    return None if len(a) == len(b) else min(len(a), len(b))


def first_batch_apart(a: Sequence[Sequence[int]], b: Sequence[Sequence[int]]) -> int | None:
    """The first step whose frames differ (None: the same frames at every step)."""
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if list(x) != list(y):
            return i
    return None if len(a) == len(b) else min(len(a), len(b))


def _spread(runs: Sequence[dict[str, Any]]) -> float:
    """The largest loss difference between a repeat and the first one of the same side."""
    return max((loss_diff(runs[0]["losses"], r["losses"]) for r in runs[1:]), default=0.0)


def median_ms(runs: Sequence[dict[str, Any]], key: str = "update_s") -> float | None:
    """The median of every step's ``key`` (update_s, update_cpu_s) over the repeats, in ms:
    the trainer alone, without data loading, far steadier than a loop's wall time."""
    times = [t for r in runs for t in r.get(key) or ()]
    return 1e3 * statistics.median(times) if times else None


def cpu_steps_per_s(runs: Sequence[dict[str, Any]]) -> float | None:
    """The median over the repeats of steps per CPU second of the loop (None: not recorded)."""
    rates = [len(r["losses"]) / r["loop_cpu_s"] for r in runs if r.get("loop_cpu_s")]
    return statistics.median(rates) if rates else None


def summarize(
    policy: str,
    align_rng: bool,
    lerobot_runs: Sequence[dict[str, Any]],
    site_runs: Sequence[dict[str, Any]],
    loss_tol: float,
) -> dict[str, Any]:
    """One row: median steps/s and their ratio, max peak RSS and their delta, loss diffs.

    Losses are compared between the first repeat of each side (every repeat of a side is
    the same computation; ``*_repeat_spread`` says how far they are apart).
    """
    if not lerobot_runs or not site_runs:
        raise ValueError("summarize needs at least one run of each side")
    lt_sps = statistics.median(r["steps_per_s"] for r in lerobot_runs)
    site_sps = statistics.median(r["steps_per_s"] for r in site_runs)
    lt_rss = max(r["peak_rss_bytes"] for r in lerobot_runs)
    site_rss = max(r["peak_rss_bytes"] for r in site_runs)
    lt, site = lerobot_runs[0], site_runs[0]
    diff = loss_diff(lt["losses"], site["losses"])
    ratio = site_sps / lt_sps
    delta_gb = (site_rss - lt_rss) / GB
    apart = None
    if lt.get("batch_index") and site.get("batch_index"):
        apart = first_batch_apart(lt["batch_index"], site["batch_index"])
    same_until = len(lt["losses"]) if apart is None else apart
    row: dict[str, Any] = {
        "policy": policy,
        "align_rng": align_rng,
        "repeats": min(len(lerobot_runs), len(site_runs)),
        "steps": len(lt["losses"]),
        "lerobot_steps_per_s": lt_sps,
        "site_steps_per_s": site_sps,
        "ratio": ratio,
        "lerobot_peak_rss_bytes": lt_rss,
        "site_peak_rss_bytes": site_rss,
        "rss_delta_gb": delta_gb,
        "lerobot_update_ms_median": median_ms(lerobot_runs),
        "site_update_ms_median": median_ms(site_runs),
        "lerobot_update_cpu_ms_median": median_ms(lerobot_runs, "update_cpu_s"),
        "site_update_cpu_ms_median": median_ms(site_runs, "update_cpu_s"),
        "lerobot_cpu_steps_per_s": cpu_steps_per_s(lerobot_runs),
        "site_cpu_steps_per_s": cpu_steps_per_s(site_runs),
        "loss_max_abs_diff": diff,
        "loss_first_diverging_step": first_diverging_step(lt["losses"], site["losses"], loss_tol),
        "loss_tol": loss_tol,
        # Whether both sides saw the same frames, and the loss diff over the steps they did.
        "batches_recorded": bool(lt.get("batch_index") and site.get("batch_index")),
        "batches_first_apart": apart,
        "lerobot_batch_at_apart": (
            len(lt["batch_index"][apart])
            if apart is not None and apart < len(lt["batch_index"])
            else None
        ),
        "loss_max_abs_diff_same_batches": (
            loss_diff(lt["losses"][:same_until], site["losses"][:same_until])
            if same_until and lt.get("batch_index") and site.get("batch_index")
            else None
        ),
        "lerobot_losses": list(lt["losses"]),
        "site_losses": list(site["losses"]),
        "lerobot_repeat_spread": _spread(lerobot_runs),
        "site_repeat_spread": _spread(site_runs),
        "site_losses_from": site.get("losses_from", "?"),
        "speed_ok": ratio >= SPEED_TARGET,
        "rss_ok": delta_gb <= RSS_TARGET_GB,
        "loss_ok": diff <= loss_tol,
    }
    if any(r.get("gpu_peak_bytes") is not None for r in (*lerobot_runs, *site_runs)):
        row["lerobot_gpu_peak_bytes"] = max(r.get("gpu_peak_bytes") or 0 for r in lerobot_runs)
        row["site_gpu_peak_bytes"] = max(r.get("gpu_peak_bytes") or 0 for r in site_runs)
    return row


def _mode(row: dict[str, Any]) -> str:
    return "aligned" if row["align_rng"] else "as is"


def _or_dash(value: object, fmt: str = "") -> str:
    return "-" if value is None else format(value, fmt)


HEADER = (
    "| policy | RNG | lerobot-train steps/s | site steps/s | ratio "
    "| lerobot-train peak RSS (GB) | site peak RSS (GB) | delta (GB) | loss max abs diff "
    "| first step apart (loss) | first step apart (frames) | loss diff, same frames |"
)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The markdown table of ``summarize`` rows; a target missed is marked with !."""
    lines = [HEADER, "|" + "---|" * 12]
    for r in rows:
        seen = r["batches_recorded"]
        same = _or_dash(r["loss_max_abs_diff_same_batches"], ".3g") if seen else "?"
        lines.append(
            f"| {r['policy']} | {_mode(r)} "
            f"| {r['lerobot_steps_per_s']:.2f} | {r['site_steps_per_s']:.2f} "
            f"| {r['ratio']:.3f}{'' if r['speed_ok'] else ' !'} "
            f"| {r['lerobot_peak_rss_bytes'] / GB:.3f} | {r['site_peak_rss_bytes'] / GB:.3f} "
            f"| {r['rss_delta_gb']:+.3f}{'' if r['rss_ok'] else ' !'} "
            f"| {r['loss_max_abs_diff']:.3g}{'' if r['loss_ok'] else ' !'} "
            f"| {_or_dash(r['loss_first_diverging_step'])} "
            f"| {_or_dash(r['batches_first_apart']) if seen else '?'} | {same} |"
        )
    return "\n".join(lines)


def _ratio(site: float | None, lt: float | None, fmt: str = ".1f") -> tuple[str, str, str]:
    if site is None or lt is None:
        return _or_dash(lt, fmt), _or_dash(site, fmt), "-"
    return format(lt, fmt), format(site, fmt), f"{site / lt:.3f}"


def format_update(rows: Sequence[dict[str, Any]]) -> str:
    """Per side: the median update_policy wall and CPU time (ms), and steps per CPU second
    of the loop, each with site / lerobot-train; '' when no row recorded them."""
    timed = [r for r in rows if r.get("lerobot_update_ms_median") is not None]
    if not timed:
        return ""
    lines = [
        "| policy | RNG | update wall (ms): lerobot-train, site, ratio "
        "| update CPU (ms): lerobot-train, site, ratio "
        "| loop steps per CPU s: lerobot-train, site, ratio |",
        "|---|---|---|---|---|",
    ]
    for r in timed:
        wall = _ratio(r["site_update_ms_median"], r["lerobot_update_ms_median"])
        cpu = _ratio(r.get("site_update_cpu_ms_median"), r.get("lerobot_update_cpu_ms_median"))
        sps = _ratio(r.get("site_cpu_steps_per_s"), r.get("lerobot_cpu_steps_per_s"), ".2f")
        cells = " | ".join(", ".join(x) for x in (wall, cpu, sps))
        lines.append(f"| {r['policy']} | {_mode(r)} | {cells} |")
    return "\n".join(lines)


def format_gpu(rows: Sequence[dict[str, Any]]) -> str:
    """Peak GPU memory per side (MiB) of the rows that have it; '' when none has."""
    gpu = [r for r in rows if "site_gpu_peak_bytes" in r]
    if not gpu:
        return ""
    lines = [
        "| policy | RNG | lerobot-train peak GPU (MiB) | site peak GPU (MiB) |",
        "|---|---|---|---|",
    ]
    for r in gpu:
        lines.append(
            f"| {r['policy']} | {_mode(r)} | {r['lerobot_gpu_peak_bytes'] / 2**20:.0f} "
            f"| {r['site_gpu_peak_bytes'] / 2**20:.0f} |"
        )
    return "\n".join(lines)


def notes(rows: Sequence[dict[str, Any]]) -> list[str]:
    """What the figures say about each policy's losses, read from the rows alone."""
    out = []
    by_policy: dict[str, dict[bool, dict[str, Any]]] = {}
    for r in rows:
        by_policy.setdefault(r["policy"], {})[r["align_rng"]] = r
    for policy, modes in by_policy.items():
        aligned, as_is = modes.get(True), modes.get(False)
        for row in (as_is, aligned):
            if row is None or row["batches_first_apart"] is None:
                continue
            n = row["lerobot_batch_at_apart"]
            short = f" (lerobot-train's batch there has {n} frames)" if n is not None else ""
            before = _or_dash(row["loss_max_abs_diff_same_batches"], ".3g")
            out.append(
                f"{policy}, {_mode(row)}: the frames part at step {row['batches_first_apart']}"
                f"{short}; the loss diff over the steps before it is {before}."
            )
        if aligned is None:
            continue
        same = aligned["loss_max_abs_diff_same_batches"]
        if (
            same is not None
            and same <= aligned["loss_tol"]
            and as_is is not None
            and as_is["loss_first_diverging_step"] == 0
        ):
            out.append(
                f"{policy}: as is, the losses differ from step 0 "
                f"(max {as_is['loss_max_abs_diff']:.3g}); with torch re-seeded right "
                f"before the first update on both sides they agree to {same:.3g} over "
                "the same frames: the difference is the torch RNG state at the first "
                "update."
            )
    return out
