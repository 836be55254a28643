"""`decent-vla report --paper-table I|II|III|IV|V RUN...`: the paper's tables from runs.

Each table has the paper's rows and columns (Sec. V), filled from the runs' own files:
success rates from their LIBERO evaluations (experiment/evalscores.py) at the
best evaluated round, parameter counts from the server's checkpoint manifest, personal
parameter counts from a site's personal state, payloads as bf16 bytes. A cell the runs
cannot fill shows "-" (e.g. an axis of LIBERO-PRO never evaluated).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from dvla.common.config import LerobotBackendConfig
from dvla.common.state_layout import META_FILE, StateLayout
from dvla.experiment.evalscores import PRO_AXES, RoundScores, best, read_scores
from dvla.experiment.report import (
    ReportError,
    RunData,
    _scope,
    _strategy,
    human_bytes,
    markdown_table,
    read_run,
)

SUITES = [("Spatial", "libero_spatial"), ("Object", "libero_object"),
          ("Goal", "libero_goal"), ("Long", "libero_10")]  # fmt: skip
TABLES = ("I", "II", "III", "IV", "V")


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def _policy(run: RunData) -> str:
    b = run.config.backend
    return b.policy if isinstance(b, LerobotBackendConfig) else b.name


def _training(run: RunData) -> str:
    if run.config.eval.only:
        return "Centralized (released checkpoint)"
    return "Centralized" if run.config.num_clients == 1 else "Federated"


def scope_params(run: RunData) -> int | None:
    """Parameters the run federated: its last checkpoint's manifest."""
    ckpts = StateLayout(run.run_dir / "server").checkpoint_dirs()
    metas = [d / META_FILE for _, d in ckpts if (d / META_FILE).is_file()]
    if not metas:
        return None
    manifest = json.loads(metas[-1].read_text()).get("manifest", [])
    return sum(math.prod(t["shape"]) for t in manifest)


def personal_params(run: RunData) -> int | None:
    """Parameters that stayed at the sites: one site's personal state (all hold the same)."""
    from safetensors import safe_open

    files = sorted((run.run_dir / "sites").glob("site-*/personal/*.safetensors"))
    if not files:
        return None
    with safe_open(str(files[0]), framework="np") as f:
        names = f.keys()
        return sum(math.prod(f.get_slice(name).get_shape()) for name in names)


def _billions(n: int | None) -> str:
    """Parameter counts as the paper prints them (0.40 B); small stand-ins in M or units."""
    if n is None:
        return "-"
    if n >= 10**8:
        return f"{n / 1e9:.2f} B"
    return f"{n / 1e6:.2f} M" if n >= 10**4 else str(n)


def _payload(n: int | None) -> str:
    return "-" if n is None else human_bytes(2 * n)


def _suite_cells(rs: RoundScores | None) -> list[str]:
    if rs is None:
        return ["-"] * (len(SUITES) + 1)
    by_suite = rs.by_suite
    return [_pct(by_suite.get(key)) for _, key in SUITES] + [_pct(rs.success)]


def _grouped(
    runs: list[RunData],
    head: list[str],
    row: Callable[[RunData, dict[int, RoundScores]], list[str]],
) -> str:
    """Rows under one heading per policy, in the order the runs were given."""
    rows: list[list[str]] = []
    for policy in dict.fromkeys(_policy(r) for r in runs):
        rows.append([f"**{policy}**"] + [""] * (len(head) - 1))
        for run in (r for r in runs if _policy(r) == policy):
            rows.append(row(run, read_scores(run.run_dir)))
    return markdown_table(head, rows)


def table(which: str, run_dirs: list[Path]) -> str:
    if which not in TABLES:
        raise ReportError(f"--paper-table {which!r}; valid: {', '.join(TABLES)}")
    runs = [read_run(d) for d in run_dirs]
    suites = [name for name, _ in SUITES]
    if which == "I":
        head = ["Training", *suites, "Overall"]
        return _grouped(
            runs, head, lambda r, s: [f"{_training(r)} ({r.name})", *_suite_cells(best(s.values()))]
        )
    if which == "II":
        head = ["Update parameterization", "Params", "Payload", "Success (%)"]

        def row2(r: RunData, s: dict[int, RoundScores]) -> list[str]:
            n, b = scope_params(r), best(s.values())
            return [f"{_scope(r.config)} ({r.name})", _billions(n), _payload(n),
                    _pct(b.success if b else None)]  # fmt: skip

        return _grouped(runs, head, row2)
    if which == "III":
        head = ["Federated scope", "Shared", "Personal", "Payload", "Personalized success (%)"]

        def row3(r: RunData, s: dict[int, RoundScores]) -> list[str]:
            n, b = scope_params(r), best(s.values(), "merged_personalized")
            return [f"{_scope(r.config)} ({r.name})", _billions(n), _billions(personal_params(r)),
                    _payload(n), _pct(b.merged_personalized if b else None)]  # fmt: skip

        return _grouped(runs, head, row3)
    if which == "IV":
        head = ["Algorithm", *suites, "Overall"]
        rows = [
            [
                f"{_strategy(r.config)} ({r.name})",
                *_suite_cells(best(read_scores(r.run_dir).values())),
            ]
            for r in runs
        ]
        return markdown_table(head, rows)
    head = ["Training", "Base", *(a.capitalize() for a in PRO_AXES), "Overall"]

    def row5(r: RunData, s: dict[int, RoundScores]) -> list[str]:
        b = best(s.values())  # the model the paper rescores: the best round's
        if b is None:
            return [f"{_training(r)} ({r.name})"] + ["-"] * 6
        return [f"{_training(r)} ({r.name})", _pct(b.success),
                *(_pct(b.variant(a)) for a in PRO_AXES), _pct(b.pro_overall)]  # fmt: skip

    return _grouped(runs, head, row5)


def paper_table_command(which: str, run_dirs: list[str]) -> int:
    """``decent-vla report RUN [RUN ...] --paper-table I..V``: print the table; 0 on
    success, 2 when a run or the table's name is unusable."""
    try:
        print(table(which, [Path(d) for d in run_dirs]))
    except (ReportError, OSError) as err:
        print(f"decent-vla report: {err}", file=sys.stderr)
        return 2
    return 0
