"""`decent-vla eval RUN --cross-site`: every site's model, and the global one, on every
site's tasks.

As NVFlare's cross-site model evaluation: a K x K table, row = whose model (site-K's own:
the global scope plus its personal part where the run kept personal parameters, else
the global model), column = whose tasks (the tasks the partition gives that site), plus
the global model's row. The diagonal is each site's personalized success; the rest says
how a site's model carries over. Everything lands in RUN/eval/cross-site/round-N/
(cross_site.json, cross_site.md, cross_site.png and each model's own results.json under
MODEL/), never in RUN/eval/round-N/site-K/, whose results Table III pools as
"personalized success".
"""

from __future__ import annotations

import io
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from dvla.common.atomic import write_bytes_atomic, write_json_atomic
from dvla.common.config import ExperimentConfig, load_config
from dvla.eval.protocol import PAPER_EPISODES_PER_TASK, partial_reasons, protocol
from dvla.eval.results import EpisodeResult, success_overall

log = structlog.get_logger("dvla.eval")

CROSS_SITE_FORMAT = "dvla.eval.cross-site/v1"
GLOBAL = "global"
# The heatmap's size in inches at HEATMAP_DPI: a fixed layout, so the PNG's pixel size is
# a function of K alone (heatmap_size).
HEATMAP_DPI = 100

Selection = dict[str, set[int]]
# (policy directory, --tasks filter, results directory) -> the episodes scored there.
Scorer = Callable[[Path, str, Path], list[EpisodeResult]]


@dataclass(frozen=True)
class CrossSiteRequest:
    run: Path
    round: int | None = None
    episodes: int | None = None  # per task (default eval.n_episodes_per_task)
    max_steps: int | None = None
    image_size: int | None = None
    replan_steps: int | None = None
    n_envs: int = 1
    device: str | None = None
    out: Path | None = None  # default RUN/eval/cross-site/round-N
    quiet: bool = False


def task_filter(selection: Mapping[str, set[int]]) -> str:
    """``--tasks`` text of a selection (``libero_spatial:0,libero_spatial:2``)."""
    return ",".join(f"{s}:{t}" for s in selection for t in sorted(selection[s]))


def site_selections(run: Path, suites: list[str]) -> dict[str, Selection]:
    """Each site's own LIBERO tasks, from the run's partition (needs prepare_libero)."""
    from dvla.common.partition import PartitionManifest
    from dvla.eval.command import site_instructions
    from dvla.eval.tasks import selection_for_instructions

    path = run / "partition.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; --cross-site needs the run's partition")
    sites = [c.site_id for c in PartitionManifest.from_json(path.read_text()).clients]
    out: dict[str, Selection] = {}
    for site in sites:
        chosen = selection_for_instructions(site_instructions(run, site), suites)
        out[site] = {s: set(ids or ()) for s, ids in chosen.items()}
    return out


def has_personal(run: Path, round_: int, site: str) -> bool:
    """Whether the run kept personal parameters for ``site`` (as export_round finds them)."""
    pinned = run / "eval" / f"round-{round_}" / site / "personal"
    return pinned.is_dir() or (run / "sites" / site / "personal").is_dir()


def matrix(
    scored: Mapping[str, list[EpisodeResult]], tasks: Mapping[str, Selection]
) -> dict[str, dict[str, float | None]]:
    """model -> site -> success of the model on that site's tasks (None: no episode)."""
    out: dict[str, dict[str, float | None]] = {}
    for model, episodes in scored.items():
        out[model] = {}
        for site, sel in tasks.items():
            mine = [e for e in episodes if e.task_id in sel.get(e.suite, set())]
            out[model][site] = success_overall(mine) if mine else None
    return out


def cross_site_document(
    round_: int | None,
    scored: Mapping[str, list[EpisodeResult]],
    tasks: Mapping[str, Selection],
    personalized: Mapping[str, bool],
    max_steps: int | None,
) -> dict[str, Any]:
    """The content of cross_site.json."""
    everything = [e for eps in scored.values() for e in eps]
    p = protocol([(everything, max_steps)])
    partial = (
        partial_reasons(p, episodes_per_task=PAPER_EPISODES_PER_TASK, suites=None) if p else []
    )
    return {
        "format": CROSS_SITE_FORMAT,
        "round": round_,
        "sites": list(tasks),
        "models": list(scored),
        "personalized": dict(personalized),
        "tasks": {site: task_filter(sel).split(",") if sel else [] for site, sel in tasks.items()},
        "episodes_per_task": p.episodes_cell if p else None,
        "max_steps": max_steps,
        "partial": partial,
        "success": matrix(scored, tasks),
        "num_episodes": {m: len(eps) for m, eps in scored.items()},
    }


def markdown(doc: Mapping[str, Any]) -> str:
    sites = doc["sites"]
    cap = "standard" if doc["max_steps"] is None else str(doc["max_steps"])
    lines = [
        f"# Cross-site evaluation: round {doc['round']}",
        "",
        "Success (%) of each model (row) on each site's own tasks (column); the diagonal "
        "is the site's personalized success.",
        "",
        f"episodes per task: {doc['episodes_per_task']}; step cap: {cap}"
        + (f"; partial: {'; '.join(doc['partial'])}" if doc["partial"] else ""),
        "",
        "| model | " + " | ".join(f"{s} tasks" for s in sites) + " |",
        "| --- |" + " ---: |" * len(sites),
    ]
    for model in doc["models"]:
        label = model if model == GLOBAL or doc["personalized"][model] else f"{model} (global)"
        row = doc["success"][model]
        cells = ["-" if row[s] is None else f"{100 * row[s]:.2f}" for s in sites]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def heatmap_size(k: int) -> tuple[int, int]:
    """Pixel (width, height) of the heatmap of K sites (K + 1 rows, K columns)."""
    w, h = _figsize(k)
    return round(w * HEATMAP_DPI), round(h * HEATMAP_DPI)


def _figsize(k: int) -> tuple[float, float]:
    return 2.5 + 1.0 * k, 1.5 + 0.6 * (k + 1)


def heatmap_png(doc: Mapping[str, Any]) -> bytes:
    """The K x K (+ global row) table as a PNG heatmap (matplotlib, Agg: no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    sites, models = doc["sites"], doc["models"]
    rows = [[doc["success"][m][s] for s in sites] for m in models]
    grid = np.array([[np.nan if v is None else v for v in row] for row in rows])
    fig, ax = plt.subplots(figsize=_figsize(len(sites)), dpi=HEATMAP_DPI)
    try:
        ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(sites)), [f"{s} tasks" for s in sites], fontsize=7)
        ax.set_yticks(range(len(models)), models, fontsize=7)
        for i in range(len(models)):
            for j in range(len(sites)):
                text = "-" if np.isnan(grid[i, j]) else f"{100 * grid[i, j]:.0f}"
                ax.text(j, i, text, ha="center", va="center", color="w", fontsize=7)
        ax.set_title(f"cross-site success (%), round {doc['round']}", fontsize=8)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=HEATMAP_DPI)  # no bbox: a fixed pixel size
    finally:
        plt.close(fig)
    return buf.getvalue()


def write_cross_site(out: Path, doc: Mapping[str, Any]) -> dict[str, Path]:
    paths = {
        "json": out / "cross_site.json",
        "markdown": out / "cross_site.md",
        "png": out / "cross_site.png",
    }
    write_json_atomic(paths["json"], doc)
    write_bytes_atomic(paths["markdown"], markdown(doc).encode())
    write_bytes_atomic(paths["png"], heatmap_png(doc))
    return paths


def _libero_scorer(req: CrossSiteRequest, exp: ExperimentConfig) -> Scorer:
    from dvla.eval.command import EvalRequest, eval_device, run_eval

    device = eval_device(req.device, exp)

    def score(policy: Path, tasks: str, out: Path) -> list[EpisodeResult]:
        doc = run_eval(
            EvalRequest(
                target=policy,
                tasks=tasks,
                max_steps=req.max_steps,
                image_size=req.image_size or exp.eval.image_size,
                n_envs=req.n_envs,
                episodes=req.episodes or exp.eval.n_episodes_per_task,
                replan_steps=req.replan_steps or exp.eval.replan_steps,
                out=out,
                device=device,
                quiet=req.quiet,
            )
        )
        return [EpisodeResult(**e) for e in doc["episodes"]]

    return score


def run_cross_site(req: CrossSiteRequest, score: Scorer | None = None) -> dict[str, Any]:
    """Score every model on every site's tasks; write the table; return its document.
    ``score`` replaces the LIBERO rollouts (tests score with a stand-in)."""
    from dvla.common.config import LIBERO_SUITES
    from dvla.eval.command import checkpoint_dir, export_round, is_run_dir
    from dvla.eval.libero_setup import prepare_libero

    if not is_run_dir(req.run):
        raise ValueError(
            f"{req.run} is not a run directory (no config.sha256): --cross-site needs a run"
        )
    exp = load_config(req.run / "config.yaml")
    round_, _ = checkpoint_dir(req.run, req.round)
    prepare_libero()
    suites = list(exp.eval.benchmark.suites) if exp.eval.benchmark else list(LIBERO_SUITES)
    tasks = site_selections(req.run, suites)
    every = task_filter({s: set().union(*(t.get(s, set()) for t in tasks.values()))
                         for s in dict.fromkeys(s for t in tasks.values() for s in t)})  # fmt: skip
    out = req.out or req.run / "eval" / "cross-site" / f"round-{round_}"
    score = score or _libero_scorer(req, exp)
    personalized = {site: has_personal(req.run, round_, site) for site in tasks}
    log.info("eval.cross_site.started", round=round_, sites=len(tasks), tasks=every)
    scored: dict[str, list[EpisodeResult]] = {}
    scored[GLOBAL] = score(export_round(exp, req.run, round_, None), every, out / GLOBAL)
    log.info("eval.cross_site.model", round=round_, model=GLOBAL, episodes=len(scored[GLOBAL]))
    for site in tasks:
        if not personalized[site]:  # no personal part: the site's model is the global one
            scored[site] = scored[GLOBAL]
            continue
        policy = export_round(exp, req.run, round_, site)
        scored[site] = score(policy, every, out / site)
        log.info("eval.cross_site.model", round=round_, model=site, episodes=len(scored[site]))
    ordered = {m: scored[m] for m in [*tasks, GLOBAL]}
    doc = cross_site_document(round_, ordered, tasks, personalized, req.max_steps)
    paths = write_cross_site(out, doc)
    log.info("eval.cross_site.done", round=round_, results=str(paths["json"]))
    return {**doc, "paths": {k: str(v) for k, v in paths.items()}}
