"""`decent-vla report --paper-table I|II|III|IV|V RUN...`: the paper's tables from runs.

Each table has the paper's rows and columns (Sec. V), filled from the runs' own files:
success rates from their LIBERO evaluations (experiment/evalscores.py) at the
best evaluated round, parameter counts from the server's checkpoint manifest, personal
parameter counts from a site's personal state, payloads as bf16 bytes. Table II's Wire
column is what a round moves per site under the run's own codecs, upload (delta codec) /
download (broadcast codec), exact before zstd (experiment/codec_bytes.py). A cell the runs
cannot fill shows "-" (e.g. an axis of LIBERO-PRO never evaluated).

Every row shows the episodes per task and the step cap of the evaluations behind its
scores, and a score from a partial evaluation (eval/protocol.py: fewer episodes, fewer
tasks or a shorter step cap than the paper's) carries a ``*`` and a note saying why.
Table III pools the sites' personalized results only when every site was scored on its
own tasks; otherwise it prints "-" and a note with the reason.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from dvla.common.config import LerobotBackendConfig
from dvla.common.state_layout import META_FILE, StateLayout
from dvla.eval.protocol import (
    PAPER_EPISODES_PER_TASK,
    RELEASED_CHECKPOINT_EPISODES_PER_TASK,
    SUITE_NUM_TASKS,
    partial_reasons,
    protocol,
)
from dvla.eval.results import EpisodeResult
from dvla.experiment.codec_bytes import direction_bytes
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
ALL_SUITES = [key for _, key in SUITES]
TABLES = ("I", "II", "III", "IV", "V")
WIRE_NOTE = (
    "\n\nPayload: bf16 bytes per direction per site per round (the paper's measure). Wire: "
    "per site per round under each run's codecs, upload (transfer.delta_codec) / download "
    "(transfer.broadcast_codec), before compression; zstd may shrink each further, and the "
    "run measures the wire bytes per round (rounds.jsonl bytes_up_wire, bytes_down_wire)."
)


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


def _wire(run: RunData, n: int | None) -> str:
    """Upload / download per site per round under the run's codecs, before zstd."""
    if n is None:
        return "-"
    up, down = direction_bytes(run.config, n)
    return f"{human_bytes(up.nbytes)} / {human_bytes(down.nbytes)}"


class _Row:
    """One row's score cells, their protocol columns and the notes they call for."""

    def __init__(self, run: RunData, label: str, notes: list[str]) -> None:
        self.run, self.label, self.notes = run, label, notes
        self.parts: list[tuple[list[EpisodeResult], int | None]] = []
        self.reasons: list[str] = []

    def score(
        self,
        value: float | None,
        parts: list[tuple[list[EpisodeResult], int | None]],
        suites: list[str] | None,
    ) -> str:
        """The score in percent, ``*`` when its evaluation is partial (see the notes)."""
        if value is None:
            return "-"
        self.parts += parts
        p = protocol(parts)
        required = (
            RELEASED_CHECKPOINT_EPISODES_PER_TASK
            if self.run.config.eval.only
            else PAPER_EPISODES_PER_TASK
        )
        why = partial_reasons(p, episodes_per_task=required, suites=suites) if p else []
        self.reasons += [r for r in why if r not in self.reasons]
        return f"{100 * value:.2f}*" if why else f"{100 * value:.2f}"

    def dash(self, column: str, reason: str) -> str:
        self.notes.append(f"- {self.label}, {column}: - because {reason}")
        return "-"

    def protocol_cells(self) -> list[str]:
        """Episodes per task and step cap of every evaluation behind the row's scores."""
        if self.reasons:
            self.notes.append(f"- {self.label}: * partial: {'; '.join(self.reasons)}")
        p = protocol(self.parts)
        return ["-", "-"] if p is None else [p.episodes_cell, p.step_cap_cell]


PROTOCOL_HEAD = ["Ep/task", "Step cap"]


def _suite_cells(row: _Row, rs: RoundScores | None) -> list[str]:
    if rs is None or not rs.base:
        return ["-"] * (len(SUITES) + 1)
    cap, by_suite = rs.max_steps.get(""), rs.by_suite
    cells = [
        row.score(by_suite.get(key), [([e for e in rs.base if e.suite == key], cap)], [key])
        for _, key in SUITES
    ]
    return [*cells, row.score(rs.success, [(rs.base, cap)], ALL_SUITES)]


RowFn = Callable[[_Row, dict[int, RoundScores]], list[str]]


def _rows(
    runs: list[RunData], label: Callable[[RunData], str], fn: RowFn, notes: list[str]
) -> Iterator[list[str]]:
    for run in runs:
        row = _Row(run, f"{label(run)} ({run.name})", notes)
        cells = fn(row, read_scores(run.run_dir))
        yield [row.label, *cells, *row.protocol_cells()]


def _grouped(
    runs: list[RunData], head: list[str], label: Callable[[RunData], str], fn: RowFn
) -> str:
    """Rows under one heading per policy, in the order the runs were given."""
    rows: list[list[str]] = []
    notes: list[str] = []
    for policy in dict.fromkeys(_policy(r) for r in runs):
        rows.append([f"**{policy}**"] + [""] * (len(head) + len(PROTOCOL_HEAD) - 1))
        rows += _rows([r for r in runs if _policy(r) == policy], label, fn, notes)
    return _with_notes(markdown_table(head + PROTOCOL_HEAD, rows), notes)


def _with_notes(text: str, notes: list[str]) -> str:
    if not notes:
        return text
    legend = (
        "\n\nNotes (* partial: fewer episodes per task than the paper's "
        f"{PAPER_EPISODES_PER_TASK}, or {RELEASED_CHECKPOINT_EPISODES_PER_TASK} for a "
        f"released checkpoint; fewer than the {SUITE_NUM_TASKS} tasks of a suite; or a step "
        "cap below the suite's standard one):\n"
    )
    return text + legend + "\n".join(notes)


def _personalized(row: _Row, scores: dict[int, RoundScores]) -> str:
    b = best(scores.values(), "merged_personalized")
    if b is None:
        tried = [rs for rs in scores.values() if rs.sites]
        if not tried:
            return "-"
        last = max(tried, key=lambda rs: rs.round)
        return row.dash("Personalized success", f"round {last.round}: {last.pooling_problem}")
    parts = [(eps, b.max_steps.get(site)) for site, eps in sorted(b.sites.items())]
    return row.score(b.merged_personalized, parts, None)


def table(which: str, run_dirs: list[Path]) -> str:
    if which not in TABLES:
        raise ReportError(f"--paper-table {which!r}; valid: {', '.join(TABLES)}")
    runs = [read_run(d) for d in run_dirs]
    suites = [name for name, _ in SUITES]
    if which == "I":
        head = ["Training", *suites, "Overall"]
        return _grouped(runs, head, _training, lambda row, s: _suite_cells(row, best(s.values())))
    if which == "II":
        head = ["Update parameterization", "Params", "Payload", "Wire (up / down)", "Success (%)"]

        def row2(row: _Row, s: dict[int, RoundScores]) -> list[str]:
            n, b = scope_params(row.run), best(s.values())
            score = (
                row.score(b.success, [(b.base or [], b.max_steps.get(""))], ALL_SUITES)
                if b
                else "-"
            )
            return [_billions(n), _payload(n), _wire(row.run, n), score]

        return _grouped(runs, head, lambda r: _scope(r.config), row2) + WIRE_NOTE
    if which == "III":
        head = ["Federated scope", "Shared", "Personal", "Payload", "Personalized success (%)"]

        def row3(row: _Row, s: dict[int, RoundScores]) -> list[str]:
            n = scope_params(row.run)
            return [_billions(n), _billions(personal_params(row.run)), _payload(n),
                    _personalized(row, s)]  # fmt: skip

        return _grouped(runs, head, lambda r: _scope(r.config), row3)
    if which == "IV":
        head = ["Algorithm", *suites, "Overall"]
        notes: list[str] = []
        rows = list(
            _rows(
                runs,
                lambda r: _strategy(r.config),
                lambda row, s: _suite_cells(row, best(s.values())),
                notes,
            )
        )
        return _with_notes(markdown_table(head + PROTOCOL_HEAD, rows), notes)
    head = ["Training", "Base", *(a.capitalize() for a in PRO_AXES), "Overall"]

    def row5(row: _Row, s: dict[int, RoundScores]) -> list[str]:
        b = best(s.values())  # the model the paper rescores: the best round's
        if b is None:
            return ["-"] * 6
        axes = [
            row.score(
                b.variant(a),
                [(b.variants.get(a, []), b.max_steps.get(f"robust-{a}"))],
                ALL_SUITES,
            )
            for a in PRO_AXES
        ]
        pro = [(b.variants.get(a, []), b.max_steps.get(f"robust-{a}")) for a in PRO_AXES]
        base = row.score(b.success, [(b.base or [], b.max_steps.get(""))], ALL_SUITES)
        return [base, *axes, row.score(b.pro_overall, pro, ALL_SUITES)]

    return _grouped(runs, head, _training, row5)


def paper_table_command(which: str, run_dirs: list[str]) -> int:
    """``decent-vla report RUN [RUN ...] --paper-table I..V``: print the table; 0 on
    success, 2 when a run or the table's name is unusable."""
    try:
        print(table(which, [Path(d) for d in run_dirs]))
    except (ReportError, OSError) as err:
        print(f"decent-vla report: {err}", file=sys.stderr)
        return 2
    return 0
