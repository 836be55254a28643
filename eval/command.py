"""`decent-vla eval`: score a lerobot pretrained directory or a run's round on LIBERO.

    decent-vla eval PRETRAINED_DIR [--out DIR]
    decent-vla eval RUN [--round N] [--site site-K] [--variant language|object|position|task]

A run's round is exported first (``export_pretrained``: the global scope, plus the site's
personal part with ``--site``) into RUN/eval/round-N[/site-K]/policy, and the results
land next to it. ``--site`` scores that site's own model on the tasks the partition
manifest gives it (paper Sec. IV-A, personalized evaluation); ``--tasks`` may narrow
them but not name another site's tasks (that is ``--cross-site``, eval/cross_site.py).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from dvla.common.config import LIBERO_SUITES, EvalConfig, ExperimentConfig, load_config
from dvla.common.state_layout import MASTER_FILE, StateLayout

log = structlog.get_logger("dvla.eval")


@dataclass(frozen=True)
class EvalRequest:
    target: Path  # a pretrained directory or a run directory
    round: int | None = None
    site: str | None = None
    variant: str = "base"
    tasks: str | None = None
    max_steps: int | None = None
    image_size: int | None = None
    n_envs: int = 1
    episodes: int | None = None
    replan_steps: int | None = None
    out: Path | None = None
    # None: the device the run trains on (its backend.device), else auto; auto: CUDA
    # when torch sees it, else CPU.
    device: str | None = None
    quiet: bool = False


def is_run_dir(path: Path) -> bool:
    return (path / "config.sha256").is_file() and (path / "config.yaml").is_file()


def checkpoint_dir(run: Path, round_: int | None) -> tuple[int, Path]:
    layout = StateLayout(run / "server")
    root = layout.checkpoints
    have = [r for r, d in layout.checkpoint_dirs() if (d / MASTER_FILE).is_file()]
    if round_ is None:
        if not have:
            raise FileNotFoundError(f"{run} has no checkpoint yet under {root}")
        round_ = have[-1]
    copy = run / "eval" / f"round-{round_}" / MASTER_FILE  # kept by the eval hook
    if copy.is_file():
        return round_, copy.parent
    if round_ not in have:
        raise FileNotFoundError(
            f"{run} has no checkpoint of round {round_} (the server keeps "
            f"the last server.keep_checkpoints); available: {have}"
        )
    return round_, layout.checkpoint(round_)


def export_round(exp: ExperimentConfig, run: Path, round_: int, site: str | None) -> Path:
    """The round's policy as a lerobot pretrained dir (reused when already exported)."""
    from dvla.client.export import export_pretrained
    from dvla.common.safetensors_flat import read_arrays

    base = run / "eval" / f"round-{round_}" / (site or "")
    out = base / "policy"
    if (out / "config.json").is_file() and (out / "model.safetensors").is_file():
        return out
    _, ckpt = checkpoint_dir(run, round_)
    personal = None
    if site is not None:  # the part pinned when the round closed, else the site's live one
        pinned = base / "personal"
        personal = pinned if pinned.is_dir() else run / "sites" / site / "personal"
    if personal is not None and not personal.is_dir():
        have = sorted(p.name for p in (run / "sites").glob("site-*") if p.is_dir())
        raise FileNotFoundError(
            f"{personal} does not exist: {site} has no personal state in {run}; sites there: {have}"
        )
    tmp = base / "policy.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    export_pretrained(
        exp,
        read_arrays(ckpt / "master.safetensors"),
        tmp,
        personal_dir=personal,
        run_stats=StateLayout(run / "server").stats,
    )
    tmp.rename(out)  # a half-written export is never mistaken for a finished one
    return out


def site_instructions(run: Path, site: str) -> list[str]:
    from dvla.common.partition import PartitionManifest

    path = run / "partition.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; --site needs the run's partition")
    client = PartitionManifest.from_json(path.read_text()).client(site)
    if not client.task_names:
        raise ValueError(f"{path} names no tasks for {site}; cannot map them to LIBERO")
    return list(client.task_names)


def _settings(req: EvalRequest, exp: ExperimentConfig | None) -> tuple[EvalConfig, list[str]]:
    ecfg = exp.eval if exp is not None else EvalConfig()
    suites = list(ecfg.benchmark.suites) if ecfg.benchmark else list(LIBERO_SUITES)
    return ecfg, suites


def _task_keys(selection: dict[str, set[int] | None]) -> set[str]:
    from dvla.eval.tasks import suite_tasks

    return {
        f"{suite}:{t}"
        for suite, ids in selection.items()
        for t in (ids if ids is not None else [x[0] for x in suite_tasks(suite)])
    }


def refuse_other_tasks(
    site: str, selection: dict[str, set[int] | None], own: dict[str, set[int] | None]
) -> None:
    """RUN/eval/round-N/site-K holds site K's model on its own tasks only: Table III pools
    those folders as personalized success. Other tasks are a cross-site evaluation."""
    other = sorted(_task_keys(selection) - _task_keys(own))
    if other:
        raise ValueError(
            f"--tasks names {len(other)} task(s) that are not {site}'s own "
            f"({', '.join(other[:5])}{', ...' if len(other) > 5 else ''}); {site}'s own "
            f"tasks: {','.join(sorted(_task_keys(own)))}. A site's model on other sites' "
            "tasks is a cross-site evaluation: `decent-vla eval RUN --cross-site` (results in "
            "RUN/eval/cross-site/), or give --out DIR outside the run's personalized results"
        )


@dataclass(frozen=True)
class ResolvedEval:
    """What a request means once the run, the round and the config have been read."""

    round: int | None
    policy: Path  # a lerobot pretrained directory
    out: Path
    selection: dict[str, set[int] | None]  # suite -> task ids (None: all)
    episodes: int  # per task
    image_size: int
    replan_steps: int | None  # None: the policy's default
    device: str = "cpu"  # resolved: cpu or cuda


def eval_device(requested: str | None, exp: ExperimentConfig | None) -> str:
    """cpu or cuda: the request's, else the run's training device (backend.device)."""
    from dvla.common.config import LerobotBackendConfig

    device = requested
    if device is None:
        trained = (
            exp.backend.device
            if exp is not None and isinstance(exp.backend, LerobotBackendConfig)
            else None
        )
        device = trained or "auto"
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "evaluation device is 'cuda' (from --device or the run's backend.device) but "
            "torch sees no CUDA device; valid here: auto, cpu"
        )
    return device


def _selection(
    req: EvalRequest, exp: ExperimentConfig | None, suites: list[str]
) -> dict[str, set[int] | None]:
    from dvla.eval.tasks import parse_task_filter, selection_for_instructions

    # --out elsewhere with --tasks: any tasks, the personalized results are not touched.
    if req.site is None or exp is None or (req.out and req.tasks):
        return parse_task_filter(req.tasks, suites)
    from dvla.eval.libero_setup import prepare_libero

    prepare_libero()  # the site's tasks are mapped through LIBERO's task lists
    own = selection_for_instructions(site_instructions(req.target, req.site), suites)
    selection = own if not req.tasks else parse_task_filter(req.tasks, suites)
    if req.out is None:
        refuse_other_tasks(req.site, selection, own)
    return selection


def resolve(req: EvalRequest) -> ResolvedEval:
    """Policy directory, output directory, episode selection and settings of a request."""

    exp = load_config(req.target / "config.yaml") if is_run_dir(req.target) else None
    ecfg, suites = _settings(req, exp)
    selection = _selection(req, exp, suites)  # refused before anything is exported
    if exp is not None:
        round_, _ = checkpoint_dir(req.target, req.round)
        policy = export_round(exp, req.target, round_, req.site)
        out = req.out or req.target / "eval" / f"round-{round_}" / (req.site or "")
    else:
        if req.round is not None or req.site is not None:
            raise ValueError(
                f"{req.target} is not a run directory (no config.sha256): "
                "--round and --site need a run"
            )
        round_, policy = None, req.target
        out = req.out or Path("runs") / "eval" / req.target.name
    if req.variant != "base":
        out = out / f"robust-{req.variant}"
    return ResolvedEval(
        round=round_,
        policy=policy,
        out=out,
        selection=selection,
        episodes=req.episodes or ecfg.n_episodes_per_task,
        image_size=req.image_size or ecfg.image_size,
        replan_steps=req.replan_steps or ecfg.replan_steps,
        device=eval_device(req.device, exp),
    )


def run_eval(req: EvalRequest, on_batch: Any = None) -> dict[str, Any]:
    """Evaluate; write results.json / results.md / metrics.prom; return the document."""
    from dvla.eval.actor import ChunkActor, default_replan, load_pretrained
    from dvla.eval.libero_setup import prepare_libero
    from dvla.eval.results import best_over_rounds, results_document, write_results
    from dvla.eval.robustness import apply_variant
    from dvla.eval.rollout import ProgressLine, evaluate
    from dvla.eval.tasks import episode_specs

    r = resolve(req)
    prepare_libero()
    loaded = load_pretrained(r.policy, r.device)
    replan = r.replan_steps or default_replan(loaded.type)
    specs = apply_variant(episode_specs(r.selection, r.episodes, req.max_steps), req.variant)
    meta = {
        "policy": str(r.policy),
        "policy_type": loaded.type,
        "round": r.round,
        "site": req.site,
        "variant": req.variant,
        "replan_steps": replan,
        "image_size": r.image_size,
        "n_envs": req.n_envs,
        "episodes_per_task": r.episodes,
        "max_steps": req.max_steps,
        "device": r.device,
    }
    log.info(
        "eval.started", episodes=len(specs), **{k: v for k, v in meta.items() if k != "policy"}
    )
    actor = ChunkActor(loaded, replan, r.image_size, on_batch=on_batch)
    progress = None if req.quiet else ProgressLine(len(specs))
    t0 = time.monotonic()
    episodes = evaluate(
        specs, actor, req.n_envs, r.image_size, on_episode=progress.update if progress else None
    )
    episodes.sort(key=lambda e: (e.suite, e.task_id, e.episode))
    doc = results_document(
        episodes, {**meta, "wall_s": round(time.monotonic() - t0, 3), "policy_calls": actor.plans}
    )
    paths = write_results(r.out, doc)
    if r.round is not None and req.site is None and req.variant == "base":
        best = best_over_rounds(req.target / "eval")
        if best is not None:
            doc["best_over_rounds"] = best
    log.info(
        "eval.done",
        success=doc["success_overall"],
        episodes=len(episodes),
        wall_s=doc["wall_s"],
        results=str(paths["json"]),
    )
    return {**doc, "paths": {k: str(v) for k, v in paths.items()}}
