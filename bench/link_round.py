"""dvla and Flower rounds over an emulated real link (issue 15, item 4).

    python bench/link_round.py [--params 10000000] [--rounds 6] [--flower] [--out FILE]

dvla: bench/transport.py's federation (a dvla-server and two bench sites that train
instantly, its default codec); each site reaches the server through a link emulator of
its own (bench/link.py: a userspace relay with a rate and a one-way delay). The HTTP/2
windows (transfer.upload_window_bytes, the server's; transfer.download_window_bytes, the
sites') run first as a user who sets nothing gets them ("defaults": the server sizes its
upload window from its memory and the sites' count, each site its download window from
the path it measures, common/link_sizing.py; the table says what they chose), then set by
hand for the link: the next power of two over twice its bandwidth-delay product, 4 MiB
at least (where that is more than 4 MiB); then once more with 1 MiB chunks
(transfer.chunk_size_bytes: the first chunk is cast and encoded before anything is
sent, and the last is decoded after it lands, so smaller chunks overlap more of the
CPU with the link). ``--flower``: Flower 1.42's
deployment runtime (bench/flower_runtime.py, its own venv) with each SuperNode behind the
same link, on the same float32 rounds.

Per link: s/round (each round's opening to the next one's, steady state from round 3
and over all rounds), the bytes on the wire per site and round, and the link floor:

    link floor = (a site's wire bytes down + up) / rate + 3 RTT

(the three round trips are the plan's long poll answering, the download's request and
the upload's acknowledgement). A dvla site posts its next long poll and its next round's
download ahead, so in series only a one-way trip each way is left: the table also gives
the round against bytes / rate + 1 RTT, a bound no protocol beats. Target: round <= 1.15 x
the link floor where the link, not the CPU, is the bottleneck. Flower's floor uses the
same formula with its own bytes (its protocol needs more round trips than three). Prints
figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from datetime import date
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flower_runtime import flower_case, flower_venv, say
from transport import STEADY_ROUND, _mean, federation_round

from dvla.common.config import UPLOAD_WINDOW_BYTES, TransferConfig
from dvla.common.logs import read_json_events
from dvla.common.state_layout import StateLayout

RESULTS = Path(__file__).resolve().parent / "results"
LINKS = [("loopback", None), ("1 Gbit/s, 40 ms RTT", (1e9, 0.020)),
         ("100 Mbit/s, 80 ms RTT", (100e6, 0.040)),
         ("10 Gbit/s, 2 ms RTT", (10e9, 0.001))]  # fmt: skip
ROUND_TRIPS = 3
MIN_WINDOW = UPLOAD_WINDOW_BYTES  # transfer.upload_window_bytes' default
DEFAULT_CHUNK = TransferConfig().chunk_size_bytes  # transfer.chunk_size_bytes at 2 sites
LINK_CHUNK = 1 << 20


def window_for(link: tuple[float, float] | None) -> int:
    """An upload window over twice the link's bandwidth-delay product (a power of two)."""
    if link is None:
        return MIN_WINDOW
    rate, delay = link
    bdp = rate / 8 * 2 * delay
    w = MIN_WINDOW
    while w < 2 * bdp:
        w *= 2
    return w


def floor_s(site_wire: float, link: tuple[float, float], round_trips: int = ROUND_TRIPS) -> float:
    rate, delay = link
    return site_wire * 8 / rate + round_trips * 2 * delay


Link = tuple[float, float] | None  # (rate in bit/s, one-way delay in s); None: loopback


def chosen_windows(work: Path) -> tuple[int | None, int | None]:
    """What the sizing chose with the windows unset: the server's upload window and the
    largest download window a site re-dialled with (None: it kept gRPC's probe)."""
    up = [
        e["upload_window_bytes"]
        for e in read_json_events(work / "server.log")
        if e.get("event") == "server.upload_window"
    ]
    down = [
        e["download_window_bytes"]
        for log in work.glob("site-*.log")
        for e in read_json_events(log)
        if e.get("event") == "site.redialed"
    ]
    return (up[-1] if up else None), (max(down) if down else None)


def dvla_case(
    work: Path,
    params: int,
    rounds: int,
    link: Link,
    window: int | None,
    down: int | None,
    chunk: int | None,
) -> dict[str, Any]:
    """One federation over ``link``; None for a window or the chunk: left unset."""
    work.mkdir(parents=True)
    fig = federation_round(
        params,
        rounds,
        work,
        site_model="memory",
        link=link,
        upload_window_bytes=window,
        chunk_size_bytes=chunk,
        download_window_bytes=down,
    )
    jsonl = StateLayout(work / "server").rounds_jsonl
    rows = [json.loads(x) for x in jsonl.read_text().splitlines()]
    per_site = [(r["bytes_up_wire"] + r["bytes_down_wire"]) / r["num_sites"] for r in rows]
    sized_up, sized_down = chosen_windows(work)
    return {
        "defaults": window is None and down is None and chunk is None,
        "sized": (sized_up, sized_down),
        "round_s": fig["round_s"],
        "round_all_s": fig["round_all_s"],
        "open_to_fold_s": _mean(r["duration_s"] for r in rows if r["round"] >= STEADY_ROUND),
        "site_wire": _mean(per_site),
        "download_s": fig["download_s"],
        "upload_s": fig["upload_s"],
        "window": window,
        "down_window": down,
        "chunk": fig["chunk_size_bytes"],  # as sized when unset
    }


def flower_link_case(bin_dir: Path, params: int, rounds: int, link: Link) -> dict[str, Any]:
    fig = flower_case(bin_dir, params, rounds, relay=True, link=link)
    return {
        "round_s": fig["round_s"],
        "round_all_s": fig["round_all_s"],
        "site_wire": fig["wire_mb_round"] * 1e6 / 2,  # both sites together, per round
    }


def report(params: int, rounds: int, results: list[tuple[str, Any, dict[str, Any]]]) -> list[str]:
    out = [
        f"{params / 1e6:.0f} M params, 2 sites (a link each), {rounds} rounds; s/round from "
        f"round {STEADY_ROUND} on (all rounds in brackets)",
        "",
        "| system | link | windows (up / down) | chunk | s/round | open -> fold s | download s "
        "| upload s | wire per site and round | link floor (s) | round / link floor "
        "| round / (bytes + 1 RTT) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, link, r in results:
        system = r["system"]
        floor = floor_s(r["site_wire"], link) if link else float("nan")
        window = chunk = "-"
        if system == "dvla":
            window = _windows_cell(r)
            chunk = f"{r['chunk'] >> 20} MiB"
        extra = (
            f"{r['open_to_fold_s']:.2f} | {r['download_s']:.2f} | {r['upload_s']:.2f}"
            if system == "dvla"
            else "- | - | -"
        )
        ratio = f"{r['round_s'] / floor:.2f}x" if link else "-"
        floor_cell = f"{floor:.2f}" if link else "-"
        bound = floor_s(r["site_wire"], link, round_trips=1) if link else float("nan")
        tight = f"{r['round_s'] / bound:.2f}x" if link else "-"
        out.append(
            f"| {system} | {name} | {window} | {chunk} | "
            f"{r['round_s']:.2f} ({r['round_all_s']:.2f}) | {extra} | "
            f"{r['site_wire'] / 1e6:.1f} MB | {floor_cell} | {ratio} | {tight} |"
        )
    return out


def _mib(n: int | None) -> str:
    return "probe" if n is None else f"{n >> 20} MiB"


def _windows_cell(r: dict[str, Any]) -> str:
    if r["defaults"]:
        up, down = r["sized"]
        return f"defaults (sized {_mib(up)} / {_mib(down)})"
    return f"{_mib(r['window'])} / {_mib(r['down_window'])}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", type=float, default=10e6)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--flower", action="store_true", help="Flower 1.42 over the same links")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    p.add_argument(
        "--links",
        type=int,
        nargs="+",
        default=list(range(len(LINKS))),
        help="which links, by index: " + ", ".join(f"{i} {n}" for i, (n, _) in enumerate(LINKS)),
    )
    p.add_argument("--defaults-only", action="store_true", help="no windows set by hand")
    args = p.parse_args()
    params = int(args.params)
    bin_dir = flower_venv() if args.flower else None
    results: list[tuple[str, Any, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory(prefix="dvla-link-") as d:
        for i in args.links:
            name, link = LINKS[i]
            # Nothing set (the sizing's), the windows set by hand for the link (where
            # that is over 4 MiB), and those windows with smaller chunks.
            sized = window_for(link)
            cases: list[tuple[int | None, int | None, int | None]] = [(None, None, None)]
            if sized != MIN_WINDOW and not args.defaults_only:
                cases.append((sized, sized, DEFAULT_CHUNK))
            if link is not None and not args.defaults_only:
                cases.append((sized, None if sized == MIN_WINDOW else sized, LINK_CHUNK))
            for window, down, chunk in cases:
                say(f"dvla over {name}, windows {window} / {down}, chunks {chunk}")
                work = Path(d) / f"dvla-{i}-{window}-{down}-{chunk}"
                r = dvla_case(work, params, args.rounds, link, window, down, chunk)
                results.append((name, link, {"system": "dvla", **r}))
            if bin_dir is not None:
                say(f"flower over {name}")
                f = flower_link_case(bin_dir, params, args.rounds, link)
                results.append((name, link, {"system": "flower", **f}))
    lines = report(params, args.rounds, results)
    print("\n" + "\n".join(lines))
    if args.out is not None:
        head = [
            "# dvla and Flower rounds over an emulated link (issue 15, item 4)",
            "",
            f"`python bench/link_round.py{' --flower' if args.flower else ''}`, {date.today()}, "
            "2 cores (a shared machine).",
            "",
        ]
        foot = [
            "",
            f"link floor = a site's wire bytes (down + up) / rate + {ROUND_TRIPS} RTT (the plan's",
            "long poll answering, the download's request, the upload's acknowledgement).",
            "A dvla site sends its next long poll and its next round's download request",
            "before its upload (the server holds both until that round opens), so only a",
            "one-way trip each way is left in series: bytes + 1 RTT, the last column, is",
            "what no protocol can beat.",
            "Windows: transfer.upload_window_bytes / transfer.download_window_bytes as set",
            "by hand, or defaults: unset, and what the sizing chose (common/link_sizing.py:",
            "the server's from its memory and 2 sites, the sites' largest from the path they",
            "measured; probe: gRPC's bandwidth-delay probe); chunk: chunk_size_bytes.",
            "On loopback a round is CPU (encode, decode, verify on 2 cores shared by three",
            "processes); behind a link the CPU overlaps the wire, and smaller chunks overlap",
            "more of it (the first chunk is encoded before anything is sent, the last is",
            "decoded after it lands).",
        ]
        args.out.write_text("\n".join([*head, *lines, *foot, ""]))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
