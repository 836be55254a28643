"""Cost curves (issue 15 item 5): round time, server and site peak RSS and wire bytes per
round against the scope's parameter count and against the number of sites, from real
federations on loopback (bench/transport.py's federation_round). Writes tables (.md,
.csv) and small PNG plots under bench/results/; asserts nothing.

    python bench/curves.py [--params 10e6 50e6 100e6 390e6] [--sites 2 4 8 16 32]
                           [--sites-params 10e6] [--rounds 4] [--curves params sites]

Parameter counts from 1 B up take the whole machine (a 3.35 B server alone holds a
13.4 GB master): pass them explicitly, on a quiet machine.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from transport import federation_round, fitting_site_model

RESULTS = Path(__file__).resolve().parent / "results"
COLUMNS = [
    ("params", "params"),
    ("sites", "sites"),
    ("chunk_mib", "chunk MiB"),
    ("round_s", "round s (steady)"),
    ("round_all_s", "round s (all rounds)"),
    ("peak_rss_mb", "server peak RSS MB"),
    ("master_mb", "master MB"),
    ("site_rss_mb", "site peak RSS MB"),
    ("site_anon_mb", "site anon RSS MB"),
    ("wire_mb_round", "wire MB/round"),
    ("server_start_s", "server start s"),
]


def measure(params: int, sites: int, rounds: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="dvla-curves-") as d:
        r = federation_round(params, rounds, Path(d), sites)
    row = {"params": float(params), "sites": float(sites), **r}
    row["wire_mb_round"] = r["wire_bytes_round"] / 1e6
    row["chunk_mib"] = r["chunk_size_bytes"] / 2**20  # sized from the sites (link_sizing)
    return row


def write_table(rows: list[dict[str, float]], stem: str, title: str) -> None:
    keys = [k for k, _ in COLUMNS]
    with open(RESULTS / f"{stem}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow([f"{r[k]:.6g}" for k in keys])
    load = os.getloadavg()[0]
    lines = [
        f"# {title}",
        "",
        f"`python bench/curves.py`, {time.strftime('%Y-%m-%d')}, load average {load:.1f} on "
        f"{os.cpu_count()} cores at the end (times are rough on a shared machine; RSS in MiB).",
        "",
        "A bench site holds its model in anonymous memory where every site's float32 model "
        "and the master fit in half the RAM; a size marked (file) holds it in a mapped file, "
        "whose dirty pages are written back every round (slower: at 100 M, 2.8 s a round "
        "against 2.2 s in memory). Chunk: transfer.chunk_size_bytes as sized from the "
        "sites when unset (common/link_sizing.py).",
        "",
        "| " + " | ".join(h for _, h in COLUMNS) + " |",
    ]
    lines.append("|" + "---|" * len(COLUMNS))
    for r in rows:
        params, sites = int(r["params"]), int(r["sites"])
        model = " (file)" if fitting_site_model(params, sites) == "file" else ""
        cells = [f"{r['params'] / 1e6:.0f} M{model}", f"{r['sites']:.0f}", f"{r['chunk_mib']:g}"]
        cells += [f"{r[k]:.2f}" if k.endswith("_s") else f"{r[k]:.0f}" for k in keys[3:]]
        lines.append("| " + " | ".join(cells) + " |")
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")


def plot(rows: list[dict[str, float]], x: str, stem: str, xlabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [r[x] / (1e6 if x == "params" else 1) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3), dpi=80)
    axes[0].plot(xs, [r["round_s"] for r in rows], "o-", label="steady")
    axes[0].plot(xs, [r["round_all_s"] for r in rows], "s--", label="all rounds")
    axes[0].set_ylabel("round s")
    axes[1].plot(xs, [r["peak_rss_mb"] for r in rows], "o-", label="server")
    axes[1].plot(xs, [r["site_rss_mb"] for r in rows], "s-", label="site (max)")
    axes[1].plot(xs, [r["master_mb"] for r in rows], ":", label="fp32 scope")
    axes[1].set_ylabel("peak RSS MB")
    axes[2].plot(xs, [r["wire_mb_round"] for r in rows], "o-")
    axes[2].set_ylabel("wire MB / round")
    for ax in axes:
        ax.set_xlabel(xlabel)
        if x == "params":
            ax.set_xscale("log")
            ax.set_yscale("log")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{stem}.png")
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", nargs="+", type=float, default=[10e6, 50e6, 100e6, 390e6])
    ap.add_argument("--sites", nargs="+", type=int, default=[2, 4, 8, 16, 32])
    ap.add_argument("--sites-params", type=float, default=10e6)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument(
        "--curves",
        nargs="+",
        choices=["params", "sites"],
        default=["params", "sites"],
        help="which curves to measure (the others' files are left as they are)",
    )
    a = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    if "params" in a.curves:
        by_params = []
        for n in a.params:
            by_params.append(measure(int(n), 2, a.rounds))
            print({k: round(v, 2) for k, v in by_params[-1].items()}, flush=True)
        write_table(by_params, "cost_params", "Cost against parameter count (2 sites, FedAvg)")
        plot(by_params, "params", "cost_params", "parameters (M)")
        print(f"wrote {RESULTS}/cost_params.*")
    if "sites" in a.curves:
        _sites_curve(a)
    return 0


def _sites_curve(a: argparse.Namespace) -> None:
    by_sites = []
    for k in a.sites:
        by_sites.append(measure(int(a.sites_params), k, a.rounds))
        print({k: round(v, 2) for k, v in by_sites[-1].items()}, flush=True)
    write_table(
        by_sites,
        "cost_sites",
        f"Cost against the number of sites ({a.sites_params / 1e6:.0f} M parameters, FedAvg)",
    )
    plot(by_sites, "sites", "cost_sites", "sites")
    print(f"wrote {RESULTS}/cost_sites.*")


if __name__ == "__main__":
    sys.exit(main())
