"""The real-robot part of ``decent-vla report``: success per site and per task, and the
stage-wise rates, from the runs' recorded trials (eval/trials.py).

The paper's Fig. real scores each model on all six tasks at every site (10 trials per
task, 60 episodes per site) and draws one bar per model and site: federated in #5C9FD4,
centralized in #EC9A55 (the colours of every federated-vs-centralized figure). A run with
one client is the centralized reference; more is federated. Each model is one (run,
round) pair, so trials of two rounds of one run never pool. The experiment's mean pools
every real trial of the model (the paper's "averaged over the 60 episodes" per site,
over all sites here). The stage-wise table counts, per model, setting and perturbation,
the fraction of judged episodes that reached at least contact, transport and success
(Sec. IV, real-to-sim); episodes recorded without a stage are left out of it.

Writes trials.md, trials.json, trials_sites.png, trials_tasks.png and (when stages were
recorded) trials_stages.png.
"""

from __future__ import annotations

import json
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvla.eval.trials import STAGES, Trial, read_trials

FEDERATED_COLOUR = "#5C9FD4"  # the paper's flcol
CENTRALIZED_COLOUR = "#EC9A55"  # the paper's centcol
ALL = "all"


@dataclass(frozen=True)
class Model:
    """One scored policy: a run's round (or final export) and its trials."""

    run: str
    round: int | str
    kind: str  # "federated" | "centralized"
    trials: tuple[Trial, ...]

    @property
    def label(self) -> str:
        at = "" if self.round == "final" else f" @ round {self.round}"
        return f"{self.kind} ({self.run}{at})"


@dataclass(frozen=True)
class Rate:
    passed: int
    total: int

    @property
    def pct(self) -> float | None:
        return None if self.total == 0 else 100.0 * self.passed / self.total

    def cell(self) -> str:
        return "-" if self.total == 0 else f"{self.pct:.1f} ({self.passed}/{self.total})"


def models_of(run_name: str, num_clients: int, trials: Sequence[Trial]) -> list[Model]:
    kind = "centralized" if num_clients == 1 else "federated"
    rounds = sorted({t.round for t in trials}, key=lambda r: (r == "final", str(r).zfill(9)))
    return [Model(run_name, r, kind, tuple(t for t in trials if t.round == r)) for r in rounds]


def _rate(trials: Sequence[Trial]) -> Rate:
    return Rate(sum(t.passed for t in trials), len(trials))


def success_by(models: Sequence[Model], key: str) -> dict[str, dict[str, Rate]]:
    """{site or task (and "all"): {model label: Rate}} over the real trials."""
    real = {m.label: [t for t in m.trials if t.setting == "real"] for m in models}
    groups = sorted({getattr(t, key) for ts in real.values() for t in ts})
    table = {
        g: {lab: _rate([t for t in ts if getattr(t, key) == g]) for lab, ts in real.items()}
        for g in groups
    }
    table[ALL] = {lab: _rate(ts) for lab, ts in real.items()}
    return table


def stage_rates(models: Sequence[Model]) -> list[dict[str, Any]]:
    """One row per (model, setting, perturbation_cm) with staged episodes: the fraction
    reaching at least each stage."""
    rows = []
    for m in models:
        staged = [t for t in m.trials if t.stage is not None]
        keys = sorted(
            {(t.setting, t.perturbation_cm) for t in staged},
            key=lambda k: (k[0], -1.0 if k[1] is None else k[1]),
        )
        for setting, cm in keys:
            group = [t for t in staged if (t.setting, t.perturbation_cm) == (setting, cm)]
            reached = [STAGES.index(str(t.stage)) for t in group]
            rows.append(
                {
                    "model": m.label,
                    "kind": m.kind,
                    "setting": setting,
                    "perturbation_cm": cm,
                    "episodes": len(group),
                    **{
                        stage: 100.0 * sum(r >= i for r in reached) / len(group)
                        for i, stage in enumerate(STAGES)
                        if stage != "none"
                    },
                }
            )
    return rows


def _md_rates(title: str, table: dict[str, dict[str, Rate]], labels: list[str]) -> str:
    from dvla.experiment.render import markdown_table

    rows = [[g, *(table[g][lab].cell() for lab in labels)] for g in table]
    return f"{title}\n\n" + markdown_table([title.split()[-1], *labels], rows)


def _md_stages(rows: list[dict[str, Any]]) -> str:
    from dvla.experiment.render import markdown_table

    body = [
        [
            r["model"],
            r["setting"],
            "-" if r["perturbation_cm"] is None else f"{r['perturbation_cm']:g}",
            str(r["episodes"]),
            *(f"{r[s]:.1f}" for s in STAGES[1:]),
        ]
        for r in rows
    ]
    headers = ["model", "setting", "perturbation (cm)", "episodes"]
    headers += [f">= {s} (%)" for s in STAGES[1:]]
    return "Stage-wise success\n\n" + markdown_table(headers, body)


def _colour(kind: str) -> str:
    return CENTRALIZED_COLOUR if kind == "centralized" else FEDERATED_COLOUR


def plot_rates(
    models: Sequence[Model], table: dict[str, dict[str, Rate]], xlabel: str, path: Path
) -> None:
    """Grouped bars: one group per site (or task) and the overall mean, one bar a model."""
    from dvla.experiment.render import _figure

    groups = list(table)
    fig = _figure(max(6.0, 1.1 * len(groups) * max(1, len(models)) + 2), 4.0)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(models))
    seen: dict[str, int] = {}
    for i, m in enumerate(models):
        n = seen[m.kind] = seen.get(m.kind, -1) + 1  # a second model of a kind is hatched
        xs = [g + (i - (len(models) - 1) / 2) * width for g in range(len(groups))]
        ys = [table[g][m.label].pct or 0.0 for g in groups]
        bars = ax.bar(
            xs, ys, width, label=m.label, color=_colour(m.kind), hatch="//" if n else None
        )
        ax.bar_label(
            bars,
            labels=[table[g][m.label].cell().split(" ")[0] for g in groups],
            fontsize="x-small",
        )
    # Task strings differ at their ends ("... on top of the red cube"): wrapped, not cut.
    ax.set_xticks(range(len(groups)), [textwrap.fill(g, 20) for g in groups], fontsize="small")
    ax.set(ylabel="success (%)", ylim=(0, 105), xlabel=xlabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    fig.savefig(path, dpi=120)


def plot_stages(rows: list[dict[str, Any]], path: Path) -> None:
    """Per (setting, perturbation) panel: bars per stage, one per model."""
    from dvla.experiment.render import _figure

    panels = sorted(
        {(r["setting"], r["perturbation_cm"]) for r in rows},
        key=lambda p: (p[0], -1.0 if p[1] is None else p[1]),
    )
    fig = _figure(3.2 * len(panels) + 1.5, 3.6)
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    stages = list(STAGES[1:])
    for ax, (setting, cm) in zip(axes, panels, strict=True):
        mine = [r for r in rows if (r["setting"], r["perturbation_cm"]) == (setting, cm)]
        width = 0.8 / len(mine)
        for i, r in enumerate(mine):
            xs = [s + (i - (len(mine) - 1) / 2) * width for s in range(len(stages))]
            ax.bar(xs, [r[s] for s in stages], width, color=_colour(r["kind"]), label=r["model"])
        ax.set_xticks(range(len(stages)), stages)
        ax.set_title(f"{setting}" + ("" if cm is None else f", {cm:g} cm"), fontsize="small")
        ax.set(ylim=(0, 105))
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("episodes reaching the stage (%)")
    axes[-1].legend(loc="upper right", fontsize="x-small")
    fig.savefig(path, dpi=120)


@dataclass(frozen=True)
class TrialReport:
    text: str
    files: tuple[Path, ...]
    doc: dict[str, Any]


def trial_report(models: Sequence[Model], out: Path) -> TrialReport:
    """The tables (markdown, JSON) and PNGs of ``models`` in ``out``; the real-world
    bars only when a real trial was recorded, the stages only when a stage was."""
    labels = [m.label for m in models]
    real = any(t.setting == "real" for m in models for t in m.trials)
    sites = success_by(models, "site") if real else {}
    tasks = success_by(models, "task") if real else {}
    stages = stage_rates(models)
    parts = []
    if real:
        parts.append(_md_rates("Real-world success (%) by site", sites, labels))
        parts.append(_md_rates("Real-world success (%) by task", tasks, labels))
    if stages:
        parts.append(_md_stages(stages))
    text = "\n\n".join(parts) or "Trials: no real trial and no stage recorded"
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "models": [
            {"label": m.label, "run": m.run, "round": m.round, "kind": m.kind} for m in models
        ],
        "by_site": {g: {lab: vars(r) for lab, r in row.items()} for g, row in sites.items()},
        "by_task": {g: {lab: vars(r) for lab, r in row.items()} for g, row in tasks.items()},
        "stages": stages,
    }
    files = [out / "trials.md", out / "trials.json"]
    files[0].write_text(text + "\n")
    files[1].write_text(json.dumps(doc, indent=1) + "\n")
    if real:
        files += [out / "trials_sites.png", out / "trials_tasks.png"]
        plot_rates(models, sites, "site", files[-2])
        plot_rates(models, tasks, "task", files[-1])
    if stages:
        files.append(out / "trials_stages.png")
        plot_stages(stages, files[-1])
    return TrialReport(text=text, files=tuple(files), doc=doc)


def runs_trial_report(runs: Sequence[Any], out: Path) -> TrialReport | None:
    """The report of the runs' trials (``RunData`` of experiment/report.py); None when no
    run has any. Raises TrialError for a corrupt trials file."""
    models = [
        m
        for run in runs
        for m in models_of(run.name, run.config.num_clients, read_trials(run.run_dir))
    ]
    return trial_report(models, out) if models else None
